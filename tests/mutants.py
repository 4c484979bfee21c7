"""Mutation check of the safety code: each unsafe mutant must fail its test (issue 20, item 2).

Run by hand, not by pytest: ``./run exec python tests/mutants.py [NAME ...] [--list]``.

For each mutant below (a text patch: one exact, unique snippet of a source file replaced by
another) it copies the installed package that holds the file (``ros_ws/install/.../<pkg>``,
checked equal to ``ros_ws/src`` first: run ``./run setup`` if it is not) into a temporary
directory, applies the patch there, puts that directory first on ``PYTHONPATH`` (so the
mutated package is the one imported, in-process and by any node a test starts) and runs the
mutant's tests with pytest. A mutant is killed when its tests fail (pytest exit status 1).
The unmutated tests are run first and must pass. Nothing in the worktree is modified.

Exit status: 0 every mutant killed, 1 a mutant survived (or the unmutated tests fail),
2 error (a patch no longer applies: the code moved; update the snippet).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / 'ros_ws' / 'src'
SITE = next((ROOT / 'ros_ws' / 'install' / 'lib').glob('python3*/site-packages'), None)


@dataclass(frozen=True)
class Mutant:
    name: str
    ros_package: str          # ros_ws/src/<ros_package>
    module: str               # path inside the Python package, e.g. inv_control/controller.py
    old: str
    new: str
    tests: tuple              # pytest node ids
    what: str


SAFETY = 'tests/unit/test_safety_mutants.py'
WALK = 'tests/unit/test_walk_mutants.py'
RPLAN = 'tests/unit/test_robust_plan.py'
RPLAN_MODELS = 'tests/unit/test_robust_plan_models.py'
DELAY = 'tests/unit/test_certificate_delay.py'
DELAY_TEETH = f'{DELAY}::test_the_walk_without_the_noise_and_box_terms_admits_what_they_break'
ROBUST = 'tests/unit/test_certificate_robust.py'
RDELAY = 'tests/unit/test_robust_delay.py'
TUBE = 'tests/unit/test_robust_tube.py'
TUBE_NODE = 'tests/integration/test_plant_tube.py'
RDELAY_DEV = (f'{RDELAY}::test_every_plant_of_a_cell_deviates_from_its_centre_transient_'
              'within_the_bound')

MUTANTS = (
    Mutant('controller-skip-reverify', 'inv_control', 'inv_control/controller.py',
           "        v = reverify(self.model, order, step=step, x=x, vg=vg, run_id=self.run_id,\n",
           "        if (order.p_ref, order.q_ref) == tuple(self.active[:2]):\n"
           "            return Ack(order, True, step, '', None)\n"
           "        v = reverify(self.model, order, step=step, x=x, vg=vg, run_id=self.run_id,\n",
           (f'{SAFETY}::test_offered_reference_in_force_is_reverified_and_refused_with_its_'
            'certificate',),
           'the controller skips re-verification of the reference in force'),
    Mutant('schedule-gain-skip-certify', 'inv_control', 'inv_control/controller.py',
           "            if not cert.admitted:\n                raise ValueError(f'the setpoint "
           "in force",
           "            if False:\n                raise ValueError(f'the setpoint in force",
           (f'{SAFETY}::test_gain_change_that_does_not_certify_is_refused_at_scheduling',),
           'schedule_gain ignores its certify check'),
    Mutant('walk-step-upper', 'inv_certificate', 'inv_certificate/_walk.py',
           "        bad = und & ~((u_max - hi >= eps) & (lo - u_min >= eps))",
           "        bad = und & ~((u_max - hi > 0) & (lo - u_min >= eps))",
           (f'{WALK}::test_zero_margin_rejection_is_decided_at_its_step',),
           "walk: per-step test u_max - hi >= eps weakened to > 0"),
    Mutant('walk-one-step-upper', 'inv_certificate', 'inv_certificate/_walk.py',
           "            if not decided and not ((u_max - hi >= eps) and (lo - u_min >= eps)):",
           "            if not decided and not ((u_max - hi > 0) and (lo - u_min >= eps)):",
           (f'{WALK}::test_zero_margin_rejection_is_decided_at_its_step',),
           "walk_one: per-step test u_max - hi >= eps weakened to > 0"),
    Mutant('walk-step-lower', 'inv_certificate', 'inv_certificate/_walk.py',
           "        bad = und & ~((u_max - hi >= eps) & (lo - u_min >= eps))",
           "        bad = und & ~((u_max - hi >= eps) & (lo - u_min > 0))",
           (f'{WALK}::test_zero_margin_rejection_is_decided_at_its_step',),
           "walk: per-step test lo - u_min >= eps weakened to > 0"),
    Mutant('walk-one-step-lower', 'inv_certificate', 'inv_certificate/_walk.py',
           "            if not decided and not ((u_max - hi >= eps) and (lo - u_min >= eps)):",
           "            if not decided and not ((u_max - hi >= eps) and (lo - u_min > 0)):",
           (f'{WALK}::test_zero_margin_rejection_is_decided_at_its_step',),
           "walk_one: per-step test lo - u_min >= eps weakened to > 0"),
    Mutant('walk-admit', 'inv_certificate', 'inv_certificate/_walk.py',
           "            good = (und & ~bad & (u_max - np.maximum(hi, sh + tail) >= eps)\n"
           "                    & (np.minimum(lo, sl - tail) - u_min >= eps))",
           "            good = (und & ~bad & (u_max - np.maximum(hi, sh + tail) > 0)\n"
           "                    & (np.minimum(lo, sl - tail) - u_min > 0))",
           (f'{WALK}::test_large_eps_decisions_agree_with_the_simulation',),
           "walk: admit rule >= eps weakened to > 0"),
    Mutant('walk-one-admit', 'inv_certificate', 'inv_certificate/_walk.py',
           "            if (not decided and not bad and (u_max - max(hi, s_hi + tail) >= eps)\n"
           "                    and (min(lo, s_lo - tail) - u_min >= eps)):",
           "            if (not decided and not bad and (u_max - max(hi, s_hi + tail) > 0)\n"
           "                    and (min(lo, s_lo - tail) - u_min > 0)):",
           (f'{WALK}::test_large_eps_decisions_agree_with_the_simulation',),
           "walk_one: admit rule >= eps weakened to > 0"),
    Mutant('walk-admit-at-start', 'inv_certificate', 'inv_certificate/_walk.py',
           "        good = ~decided & (u_max - (sh_eff + tail) >= eps) & ((sl_eff - tail) - u_min "
           ">= eps)",
           "        good = ~decided & (u_max - (sh_eff + tail) > 0) & ((sl_eff - tail) - u_min "
           "> 0)",
           (f'{WALK}::test_large_eps_decisions_agree_with_the_simulation',),
           "walk: admit rule before the first step >= eps weakened to > 0"),
    Mutant('walk-one-admit-at-start', 'inv_certificate', 'inv_certificate/_walk.py',
           "    if not decided and (u_max - (s_hi + tail) >= eps) and ((s_lo - tail) - u_min >= "
           "eps):",
           "    if not decided and (u_max - (s_hi + tail) > 0) and ((s_lo - tail) - u_min > 0):",
           (f'{WALK}::test_large_eps_decisions_agree_with_the_simulation',),
           "walk_one: admit rule before the first step >= eps weakened to > 0"),
    Mutant('dispatch-any-share', 'inv_fleet', 'inv_fleet/dispatch.py',
           "        if all(c.admitted for c in certs):\n            return sp, certs",
           "        if any(c.admitted for c in certs):\n            return sp, certs",
           (f'{SAFETY}::test_dispatch_refuses_a_split_with_one_refused_share',),
           'the dispatcher accepts a split when any share is certified'),
    Mutant('admission-set-gain-unchecked', 'inv_admission', 'inv_admission/admission.py',
           "        reason = check_gain(self.cfg.params, gain, self.cfg.ts)\n        if reason:\n"
           "            raise ValueError(reason)\n        from_step = ",
           "        from_step = ",
           (f'{SAFETY}::test_admission_set_gain_refuses_an_unstable_gain_and_keeps_its_gain',),
           'Admission.set_gain skips check_gain'),
    Mutant('fallback-ignores-proof', 'inv_certificate', 'inv_certificate/plan.py',
           "    if not cert.verified:\n        status = 'not_found'",
           "    if False:\n        status = 'not_found'",
           (f'{SAFETY}::test_fallback_plan_whose_proof_fails_is_not_found',),
           'fallback_plan ignores its own failed proof'),
    # plans under a non-nominal plant model (issue 22): tests/unit/test_robust_plan.py
    Mutant('robust-walk-drops-x0-set', 'inv_certificate', 'inv_certificate/robust_walk.py',
           "        rad = rad + kri * qk[:s] * _NORM_SLACK\n        t_rad = t_rad + kri * qk[s] * "
           "_NORM_SLACK\n",
           "        pass\n",
           (f'{RPLAN}::test_the_walk_from_a_disc_is_no_stronger_than_from_a_point_of_it',),
           'robust walk: the disc of initial states left out of the offsets and the tail'),
    Mutant('switch-set-drops-sensitivity', 'inv_certificate', 'inv_certificate/robust_plan.py',
           "        dev = dev + rho * np.hypot(d1, d2)\n",
           "        dev = dev + 0.0 * np.hypot(d1, d2)\n",
           (f'{RPLAN}::test_every_plant_of_a_cell_ends_in_its_switch_set',),
           "switch sets: the parameters' first-order spread dropped"),
    Mutant('switch-set-drops-remainder', 'inv_certificate', 'inv_certificate/robust_plan.py',
           "    radius = (dev + n_ri * rem + _REL * mag) * (1.0 + _REL)\n",
           "    radius = (dev + _REL * mag) * (1.0 + _REL)\n",
           (f'{RPLAN}::test_every_plant_of_a_cell_ends_in_its_switch_set',),
           'switch sets: the remainder and the initial set dropped'),
    Mutant('switch-set-drops-x0-set', 'inv_certificate', 'inv_certificate/robust_plan.py',
           "        rem = rem + rl.b_k[:, js] * row.x0w[:, 0, None]\n",
           "        rem = rem\n",
           (f'{RPLAN}::test_every_plant_of_a_cell_ends_in_its_switch_set',),
           'switch sets: the previous switch set not propagated'),
    Mutant('delay-plan-no-reexpression', 'inv_certificate', 'inv_certificate/delay.py',
           "                x = x + np.column_stack([dv, dw])\n",
           "                x = x\n",
           (f'{RPLAN}::test_no_delayed_plan_admission_violates_under_adversarial_sequences',),
           'delayed plan: the state not re-expressed at a switch'),
    # the delayed walk with sensor noise and a box around x0: tests/unit/test_certificate_delay.py
    Mutant('delay-drops-noise-and-box', 'inv_certificate', 'inv_certificate/delay.py',
           "    extra = noise is not None or x0_box is not None\n",
           "    extra = False\n",
           (DELAY_TEETH,),
           'delayed walk: the noise and the box around x0 left out of every radius'),
    Mutant('delay-noise-drops-vg', 'inv_certificate', 'inv_certificate/delay.py',
           "        dm = (2.0 * noise.vg) * hi_b + noise.vg * noise.vg\n",
           "        dm = 0.0 * hi_b\n",
           (f'{DELAY}::test_the_box_and_noise_radii_bound_their_responses',
            DELAY_TEETH),
           "delayed walk: the V_G measurement error's feedforward term dropped"),
    Mutant('delay-box-drops-tail', 'inv_certificate', 'inv_certificate/delay.py',
           "        box_tail[:] = c_rinv * (",
           "        box_tail[:] = 0.0 * c_rinv * (",
           (f'{DELAY}::test_the_box_and_noise_radii_bound_their_responses',),
           "delayed walk: the box around x0 left out of the tail"),
    # the robust walk with sensor noise and a box around x0: tests/unit/test_certificate_robust.py
    Mutant('robust-walk-drops-noise', 'inv_certificate', 'inv_certificate/robust_walk.py',
           "                rad, t_rad, nz = _noise_block(rl, col, offset, s, rad, t_rad, z, "
           "z_after)\n",
           "                nz = col.nz\n",
           (f'{ROBUST}::test_dropping_the_noise_from_the_robust_walk_is_caught',),
           'robust walk: the sensor noise left out of every step and the tail'),
    Mutant('robust-mask-drops-x0-box', 'inv_certificate', 'inv_certificate/robust.py',
           "    rad = _box_radius(x0_box)\n",
           "    rad = None if x0_box is None else 0.0\n",
           (f'{ROBUST}::test_dropping_the_box_around_x0_from_the_robust_walk_is_caught',),
           'robust mask: the box around x0 taken as x0 itself'),
    # the box and the delay together: tests/unit/test_robust_delay.py
    Mutant('robust-delay-drops-deviation', 'inv_certificate', 'inv_certificate/robust_delay.py',
           "            nk = (q4[c_] * nk + dl.n_r4x[c_] * (dl.rho_phi[c_] * lx "
           "+ dl.rho_gb[c_] * lw\n",
           "            nk = (q4[c_] * nk + dl.n_r4x[c_] * (0.0 * lx\n",
           (RDELAY_DEV,),
           "box and delay: the first-order spread's forcing of the remainder dropped"),
    Mutant('robust-delay-drops-sensitivity-start', 'inv_certificate',
           'inv_certificate/robust_delay.py',
           "    sv = np.concatenate([-row.s[:, cc, rr], row.ks[:, cc, rr]], axis=-1)",
           "    sv = 0.0 * np.concatenate([-row.s[:, cc, rr], row.ks[:, cc, rr]], axis=-1)",
           (RDELAY_DEV,),
           "box and delay: the sensitivities started at 0 (the equilibria's spread dropped)"),
    Mutant('robust-delay-drops-vg-deviation', 'inv_certificate',
           'inv_certificate/robust_delay.py',
           "    d_step = (dd[None, :] + rw + dl.c_r4i[:, None] * nd[:, :MAX_STEPS]) * _SLACK",
           "    d_step = (dd[None, :] + rw) * _SLACK",
           (f'{RDELAY}::test_the_v_g_changes_move_every_plant_of_a_cell_within_the_bound',),
           "box and delay: the plants' deviation of the V_G changes' response dropped"),
    # the alarm's trajectory check: tests/unit/test_robust_tube.py, test_plant_tube.py
    Mutant('tube-drops-first-order-spread', 'inv_certificate', 'inv_certificate/robust_tube.py',
           "    radius = (gen + n_ri * (n_inf + dist)",
           "    radius = (0.0 * gen + n_ri * (n_inf + dist)",
           (f'{TUBE}::test_every_plant_of_the_box_stays_in_the_tube',),
           "tube: the plants' spread of the steady state left out of the tail"),
    Mutant('tube-drops-tail-transient', 'inv_certificate', 'inv_certificate/robust_tube.py',
           "    dist = rz * (1.0 + 1e-10) + ",
           "    dist = 0.0 * rz + ",
           (f'{TUBE}::test_every_plant_of_the_box_stays_in_the_tube',),
           'tube: the transient left at the start of the tail dropped'),
    Mutant('alarm-ignores-the-trajectory', 'inv_identify', 'inv_identify/alarm.py',
           "            if ex > 0.0 and self._left_at is None:",
           "            if False:",
           (TUBE_NODE, 'tests/unit/test_identify.py::test_alarm_on_the_trajectory'),
           'plant alarm: a measured state outside the certified set not reported'),
    Mutant('admission-builds-no-tube', 'inv_admission', 'inv_admission/admission_node.py',
           "            self._tube_due = int(ack.applied_step)",
           "            self._tube_due = None",
           (TUBE_NODE,),
           'admission node: no certified set watched after a setpoint is applied'),
    # a device with one period of delay: tests/unit/test_window_delay.py
    Mutant('delayed-window-drops-command', 'inv_certificate', 'inv_certificate/window.py',
           "    both_lo = np.minimum(z[:, :2] - err[:, :2], z[:, 2:] - err[:, 2:])\n"
           "    both_hi = np.maximum(z[:, :2] + err[:, :2], z[:, 2:] + err[:, 2:])\n",
           "    both_lo = z[:, :2] - err[:, :2]\n"
           "    both_hi = z[:, :2] + err[:, :2]\n",
           ('tests/unit/test_window_delay.py::test_the_box_holds_every_state_and_held_state_at_'
            'every_switch',),
           "delayed write window: the held states of the command in force dropped from the box"),
    Mutant('delayed-window-drops-vg-changes', 'inv_certificate', 'inv_certificate/window.py',
           "            err[1:, c] += np.convolve(resp[:w, c], dd)[:w] * (1.0 + 1e-9)\n",
           "            pass\n",
           ('tests/unit/test_window_delay.py::test_the_box_holds_every_state_and_held_state_at_'
            'every_switch',),
           "delayed write window: the response to the V_G changes within the window dropped"),
    # the dispatcher under a computation delay: tests/unit/test_fleet_dispatch_delay.py
    Mutant('dispatcher-drops-delay', 'inv_fleet', 'inv_fleet/fleet_model.py',
           "        if self.delay:\n            out['delay'] = int(self.delay)\n",
           "        if False:\n            out['delay'] = int(self.delay)\n",
           ('tests/unit/test_fleet_dispatch_delay.py',),
           "dispatcher: every share certified without the loop's delay"),
    Mutant('dispatcher-envelope-at-the-measurement', 'inv_fleet', 'inv_fleet/fleet_model.py',
           "    return model.units[i].model_kw(None if vg is None else float(vg[i]), int(st[i]))",
           "    return model.units[i].model_kw(None if vg is None else float(vg[i]), 0)",
           ('tests/unit/test_fleet_dispatch_delay.py',),
           'dispatcher: the envelope not widened over the steps from the measurement to the '
           'switch'),
    # the delayed walk's V_G changes' response, per component: test_certificate_delay.py
    Mutant('delay-drops-q-response', 'inv_certificate', 'inv_certificate/delay.py',
           "                               half_q[sl, None], rz[sl, None])",
           "                               0.0 * half_q[sl, None], rz[sl, None])",
           (f'{DELAY}::test_the_box_the_walk_judges_holds_the_v_g_changes_response',),
           "delayed walk: the Q component of the V_G changes' response dropped"),
    Mutant('delay-drops-p-response', 'inv_certificate', 'inv_certificate/delay.py',
           "    half_p = (dd + rho_p) * _UP",
           "    half_p = dd * _UP",
           (f'{DELAY}::test_the_box_the_walk_judges_holds_the_v_g_changes_response',
            f'{DELAY}::test_no_delayed_admission_violates_under_adversarial_sequences'),
           "delayed walk: the P component of the V_G changes' response dropped"),

    # a fleet reservation proved under the admission's whole model
    Mutant('reservation-without-the-noise', 'inv_admission', 'inv_admission/planning.py',
           "    x0, model = adm.model_at(start)\n",
           "    x0, model = adm.start_state(start)[0], dict(adm.model_kw)\n",
           ('tests/unit/test_admission_reservation.py::test_a_share_is_proved_under_everything_'
            'a_request_is',),
           'fleet reservation: a share proved with the plant model only (no envelope, noise)'),
    # plans under the box from a set of initial states, with sensor noise:
    # tests/unit/test_robust_plan_models.py
    Mutant('robust-plan-drops-x0-box', 'inv_certificate', 'inv_certificate/robust_plan.py',
           "    rc = None if r0 is None else np.full(nc, r0)\n",
           "    rc = None\n",
           (f'{RPLAN_MODELS}::test_a_box_around_x0_that_holds_a_crossing_start_is_rejected',),
           'plan under the box: the box around x0 left out of the first switch set'),
    Mutant('robust-plan-drops-noise', 'inv_certificate', 'inv_certificate/robust_plan.py',
           "                  noise_rad=z_j)\n",
           "                  noise_rad=None)\n",
           (f'{RPLAN_MODELS}::test_noise_that_breaks_a_plan_is_rejected',),
           "plan under the box: sensor noise left out of the segments' walks"),
    Mutant('switch-set-drops-noise', 'inv_certificate', 'inv_certificate/robust_plan.py',
           "        rem = rem + noise_states(rl, noise_rad, int(steps))[:, js]\n",
           "        rem = rem\n",
           (f'{RPLAN_MODELS}::test_every_noisy_plant_ends_in_its_switch_set',),
           "switch sets: the noise's share of the state dropped"),
    Mutant('anchor-later-switch-under-model', 'inv_control', 'inv_control/plan_runner.py',
           "            if i and not nominal:\n                continue\n",
           "            pass\n",
           ('tests/unit/test_admission_model_plan.py::test_under_the_box_a_proof_ahead_of_time_'
            'covers_its_own_switch_only',),
           "proofs ahead of time: a later switch taken under a plant box (nominal inverse map)"),
    Mutant('delay-plan-drops-noise-and-box', 'inv_certificate', 'inv_certificate/robust_plan.py',
           "    grid = dict(noise=noise, x0_box=x0_box)\n    res = _delay.delayed_walk(",
           "    grid = dict(noise=None, x0_box=None)\n    res = _delay.delayed_walk(",
           (f'{RPLAN_MODELS}::test_noise_or_a_box_that_breaks_a_delayed_plan_is_rejected',),
           'delayed plan: the sensor noise and the box around x0 left out of its walks'),
    Mutant('robust-delay-plan-no-reexpression', 'inv_certificate',
           'inv_certificate/robust_delay.py',
           "                va = va + np.column_stack([y_o - y_n, wi_o - wi_n])\n",
           "                va = va\n",
           (f'{RPLAN_MODELS}::test_under_both_every_plant_of_a_cell_stays_in_its_set_across_'
            'the_switches',),
           "plan under the box and the delay: the centre's deviation not re-expressed at a switch"),
    Mutant('robust-delay-plan-drops-spread-jump', 'inv_certificate',
           'inv_certificate/robust_delay.py',
           "                    sa[i] = sa[i] + np.column_stack([s_o - s_n, k_n - k_o])\n",
           "                    sa[i] = sa[i]\n",
           (f'{RPLAN_MODELS}::test_under_both_every_plant_of_a_cell_stays_in_its_set_across_'
            'the_switches',),
           'plan under the box and the delay: the equilibria\'s first-order spread not jumped'),
    Mutant('robust-delay-drops-noise-and-box', 'inv_certificate',
           'inv_certificate/robust_delay.py',
           "    zx_step, zx_tail, zx_sup = _noise_and_box(dl, params, ts, envelope, noise, x0_box)\n",
           "    zx_step, zx_tail, zx_sup = None, None, None\n",
           (f'{RPLAN_MODELS}::test_the_walk_under_both_without_the_noise_and_box_discs_admits_'
            'what_they_break',),
           'box and delay: the sensor noise and the box around x0 left out of every plant\'s set'),
    Mutant('robust-delay-box-drops-held-state', 'inv_certificate',
           'inv_certificate/robust_delay.py',
           "            cw[:, m] = (_delay._corner_max(t[:, 2:, :2], *x0_box)\n"
           "                        + _delay._corner_max(t[:, 2:, 2:], *x0_box))\n",
           "            cw[:, m] = (_delay._corner_max(t[:, 2:, :2], *x0_box))\n",
           (f'{RPLAN_MODELS}::test_under_both_a_box_around_x0_moves_every_plant_within_its_share',),
           'box and delay: the state the command in force holds left out of the box\'s share'),
    Mutant('controller-delay-ignores-command-in-force', 'inv_control', 'inv_control/controller.py',
           "        self._held = self.model.held_state(self._in_force) if self.model.delay else None\n",
           "        self._held = None\n",
           ('tests/unit/test_admission_model_plan.py::test_a_plan_under_a_delay_is_run_by_the_'
            'controller_on_the_delayed_plant',),
           'controller, delay: the re-proof at a switch assumes the loop at rest at the state'),
    Mutant('plan-request-without-the-noise', 'inv_admission', 'inv_admission/admission.py',
           "        modelled = bool(self.model_kw) or not self.noise.is_zero\n",
           "        modelled = bool(self.model_kw)\n",
           ('tests/unit/test_admission_model_plan.py::test_a_plan_request_under_sensor_noise_is_'
            'proved_with_the_noise',),
           'admission: a plan request proved without the declared sensor noise'),
    # the audit of a delayed device's write: tests/unit/test_audit_device_delay.py
    Mutant('audit-delayed-write-ignores-command', 'inv_bag', 'inv_bag/reproof.py',
           "    command = CommandInForce(tuple(w['command'][0]), tuple(w['command'][1]), q)\n",
           "    command = CommandInForce(tuple(x), tuple(w['command'][1]), q)\n",
           ('tests/unit/test_audit_device_delay.py',),
           "audit: a delayed write re-proved as if its command in force were computed from the "
           "polled state"),
    Mutant('audit-delayed-write-without-window', 'inv_bag', 'inv_bag/reproof.py',
           "    if not msgs:\n        return (",
           "    if not msgs:\n        return '' and (",
           ('tests/unit/test_audit_device_delay.py',),
           "audit: a delayed write without the write_window message of its poll passed"),
    Mutant('audit-ignores-the-delay', 'inv_bag', 'inv_bag/audit.py',
           "    return 1 if vals == {'1'} else 0\n",
           "    return 0\n",
           ('tests/integration/test_delay_audit.py',),
           "audit: a delayed run's commands read as late (the simulator's delay ignored)"),
)


class PatchError(RuntimeError):
    pass


def _pytest(tests, pythonpath: str | None, timeout_s: float) -> tuple[int, float, str]:
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE='1')
    if pythonpath:
        env['PYTHONPATH'] = pythonpath + os.pathsep + env.get('PYTHONPATH', '')
    t0 = time.monotonic()
    try:
        r = subprocess.run([sys.executable, '-m', 'pytest', '-p', 'no:cacheprovider', '-q',
                            '-x', '--tb=line', *tests], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return -1, time.monotonic() - t0, f'timed out after {timeout_s:g} s'
    lines = [ln for ln in r.stdout.splitlines() if ln.strip()]
    where = [ln.split(str(ROOT) + '/')[-1] for ln in lines if '.py:' in ln and ': ' in ln][:1]
    tail = lines[-1:] or ['']
    return r.returncode, time.monotonic() - t0, ' | '.join(tail + where)[:300]


def _mutated_copy(m: Mutant, tmp: Path) -> Path:
    pkg = m.module.split('/')[0]
    installed = SITE / pkg
    src_file = SRC / m.ros_package / m.module
    if not installed.is_dir():
        raise PatchError(f'{installed} is missing: run ./run setup')
    text = src_file.read_text()
    if (installed.parent / m.module).read_text() != text:
        raise PatchError(f'{m.module}: the installed copy differs from ros_ws/src: run '
                         './run setup first')
    count = text.count(m.old)
    if count != 1:
        raise PatchError(f'{m.name}: the snippet occurs {count} times in {src_file} '
                         '(expected once): the code moved, update the mutant')
    shutil.copytree(installed, tmp / pkg, ignore=shutil.ignore_patterns('__pycache__'))
    (tmp / m.module).write_text(text.replace(m.old, m.new))
    return tmp


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('names', nargs='*', help='mutants to run (default: all)')
    ap.add_argument('--list', action='store_true', help='list the mutants and exit')
    ap.add_argument('--timeout', type=float, default=600.0,
                    help='per pytest run (s); a timeout counts as killed (default 600)')
    args = ap.parse_args(argv)
    if args.list:
        for m in MUTANTS:
            print(f'{m.name:32s} {m.what}')
        return 0
    chosen = [m for m in MUTANTS if not args.names or m.name in args.names]
    unknown = set(args.names) - {m.name for m in MUTANTS}
    if unknown or SITE is None:
        print(f'error: unknown mutant(s) {sorted(unknown)} (see --list)' if unknown else
              'error: no ros_ws/install: run ./run setup', file=sys.stderr)
        return 2
    tests = sorted({t for m in chosen for t in m.tests})
    rc, dt, tail = _pytest(tests, None, args.timeout)
    print(f'unmutated: {"pass" if rc == 0 else "FAIL"} ({dt:.1f} s) {tail}')
    if rc != 0:
        print('the unmutated tests must pass first', file=sys.stderr)
        return 1
    survived = []
    for m in chosen:
        with tempfile.TemporaryDirectory(prefix=f'mutant-{m.name}-') as d:
            try:
                path = _mutated_copy(m, Path(d))
            except PatchError as exc:
                print(f'error: {exc}', file=sys.stderr)
                return 2
            rc, dt, tail = _pytest(m.tests, str(path), args.timeout)
        killed = rc in (1, -1)
        if not killed:
            survived.append(m.name)
        verdict = 'killed' if killed else ('SURVIVED' if rc == 0 else f'ERROR (pytest {rc})')
        print(f'{m.name:32s} {verdict} ({dt:.1f} s) {tail}')
    print(f'{len(chosen) - len(survived)} of {len(chosen)} mutants killed'
          + (f'; survived: {", ".join(survived)}' if survived else ''))
    return 1 if survived else 0


if __name__ == '__main__':
    sys.exit(main())
