"""./run admit --plan: the printed plan and the final outcome from the controller's acks."""

from __future__ import annotations

from types import SimpleNamespace as NS

import pytest

from inv_bringup.admit import (EXIT_ADMITTED, EXIT_ERROR, EXIT_REJECTED, format_plan,
                               format_plan_outcome)


def _seg(s, p, q):
    return NS(start_step=s, p_ref=p, q_ref=q)


def _resp(status='planned', n=3):
    params = NS(vg_min=105.6, vg_max=114.4, u_min=104.5, u_max=115.5)
    cert = NS(params=params, u_min_worst=105.29, u_max_worst=115.49, compute_time_s=0.0123,
              ts=1e-3)
    segs = [_seg(4 * i, 1000.0 * i, -300.0 * i) for i in range(n)]
    return NS(plan_status=status, segments=segs, plan_duration_steps=segs[-1].start_step if segs
              else 0, plan_holds_admitted=True, certificate=cert)


def test_plan_is_printed_with_segments_duration_and_proof():
    text = format_plan(_resp(n=3), 1e-3)
    assert 'plan: planned' in text and '3 segment(s)' in text
    assert 'last switch 8 step(s) (8.0 ms)' in text and 'every hold certified: yes' in text
    assert 'step    8: [   2000.0,   -600.0]' in text
    assert '[105.290, 115.490] V' in text and '12.3 ms' in text
    long = format_plan(_resp(n=30), 1e-3)
    assert '... (19 more)' in long and long.count('    step') == 11


def test_unreachable_and_not_found_say_so():
    t = format_plan(_resp('unreachable', n=2), 1e-3)
    assert 'not steady-admissible' in t and 'plan to the suggestion' in t
    assert 'no plan was found' in format_plan(_resp('not_found', n=0), 1e-3)


@pytest.mark.parametrize('started, final, code, needle', [
    (NS(accepted=True, applied_step=50, reason=''), NS(accepted=True, applied_step=86, reason=''),
     EXIT_ADMITTED, 'PLAN COMPLETED'),
    (NS(accepted=True, applied_step=50, reason=''),
     NS(accepted=False, applied_step=60, reason='refused plan segment 3'), EXIT_REJECTED,
     'PLAN STOPPED by the controller at step 60: refused plan segment 3'),
    (NS(accepted=False, applied_step=50, reason='does not verify'), None, EXIT_REJECTED,
     'REFUSED by the controller at step 50: does not verify'),
    (NS(accepted=True, applied_step=50, reason=''), None, EXIT_ERROR, 'UNKNOWN'),
    (None, None, EXIT_ERROR, 'UNKNOWN'),
])
def test_final_outcome(started, final, code, needle):
    text, got = format_plan_outcome(_resp(), started, final, 5.0)
    assert got == code and needle in text
