"""The plant alarm of the admission node (issue 22): the identified plant leaves the box.

The certificates are proved for L within +-10 % of nominal; the simulated inverter's L is
25 % below nominal, outside that box. Two admitted setpoint steps excite the loop; once the
admission node has identified R and L from the running loop (``plant.alarm_window`` steps)
the interval lies outside the declared box and the next requests are refused with the reason
(and ERROR on ``/diagnostics``), while a run on a plant inside the box keeps admitting.
"""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

SCENARIO = """name: alarm
ts: 0.001
steps: 3200
gain: config
lead_steps: 20
x0: [0.0, 0.0]
plant: {{}}
true_plant: {{l: {true_l}}}
uncertainty: {{l_lo: 0.0036, l_hi: 0.0044}}
grid: {{kind: constant, vg: 110.0}}
requests:
  - {{at_step: 200, p: 1400.0, q: -200.0}}
  - {{at_step: 1200, p: 1000.0, q: -150.0}}
  - {{at_step: 2900, p: 700.0, q: -100.0}}
"""


def _rows(tmp_path, true_l):
    scn = tmp_path / f'alarm_{true_l}.yaml'
    scn.write_text(SCENARIO.format(true_l=true_l))
    r = subprocess.run([sys.executable, '-m', 'inv_bringup.demo', str(scn), '--bag',
                        str(tmp_path / f'alarm_{true_l}.mcap')],
                       capture_output=True, text=True, timeout=600)
    rows = [ln for ln in r.stdout.splitlines() if re.match(r'\s*[123]\s+\d+ \[', ln)]
    assert len(rows) == 3, r.stdout[-3000:] + r.stderr[-3000:]
    return rows, r


@pytest.mark.parametrize('true_l, refused', [(0.003, True), (0.0038, False)])
def test_a_plant_outside_the_box_stops_new_admissions(tmp_path, true_l, refused):
    rows, r = _rows(tmp_path, true_l)
    assert 'ADMITTED' in rows[0], rows          # before anything was identified
    if refused:     # identified from the first step's transient on (lockstep: deterministic)
        assert 'plant alarm' in rows[2] and 'outside the declared box' in rows[2], rows
        assert re.search(r'L \[[\d.]+, [\d.]+\] mH vs declared \[3\.6, 4\.4\]', rows[2]), rows
    else:
        assert all('ADMITTED' in row and 'plant alarm' not in row for row in rows), rows
        # away from rest the admission certifies from the set of states every plant of the
        # box can be in at the switch, not from the nominal prediction alone
        assert 'from any state within' in rows[1], rows[1]
