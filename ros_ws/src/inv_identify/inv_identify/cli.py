"""``./run identify BAG``: R and L of the recorded plant, intervals, residual, parameter file.

Exit 0: identified (the file written); 1: the data does not identify the plant (says why);
2: an error (bad argument, unreadable or truncated bag).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from inv_identify.estimate import DEFAULT_CONFIDENCE, Identification, IdentificationError
from inv_identify import paramfile

__all__ = ['main', 'format_result']

EXIT_OK, EXIT_NOT_IDENTIFIED, EXIT_ERROR = 0, 1, 2


def _confidence(text):
    try:
        c = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'not a number: {text!r}') from None
    if not 0.0 < c < 1.0:
        raise argparse.ArgumentTypeError(f'must be in (0, 1), e.g. 0.95, got {text}')
    return c


def _positive(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'not a number: {text!r}') from None
    if not v > 0.0 or v == float('inf'):
        raise argparse.ArgumentTypeError(f'must be a finite number > 0, got {text}')
    return v


def format_result(res, bag: str) -> list:
    """Lines of the report of a :class:`inv_identify.from_bag.BagIdentification`."""
    b, nom = res.best, res.nominal
    out = [f'identify {bag}: ts {res.ts * 1e3:g} ms, nominal omega {nom.omega:g} rad/s '
           f'(from {res.source})']
    out += ['  ' + line for line in b.summary()]
    out.append(f'  against the nominal plant R = {nom.r:g} ohm, L = {nom.l * 1e3:g} mH: '
               f'R {100 * (b.r / nom.r - 1):+.1f} %, L {100 * (b.l / nom.l - 1):+.1f} %; '
               f'nominal {"inside" if b.contains(nom.r, nom.l) else "outside"} the box')
    for dl, r in sorted(res.tried.items()):
        if isinstance(r, Identification):
            out.append(f'  delay {dl}: residual {r.residual_rms[0]:.4g} W, '
                       f'{r.residual_rms[1]:.4g} var'
                       f'{"  <- chosen (smallest residual)" if r is b else ""}')
        else:
            out.append(f'  delay {dl}: not identified: {r}')
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog='./run identify',
        description='Estimate R and L of the recorded plant from its measurements and '
                    'commands; write the box as the parameters the suite reads '
                    '(docs/identify.md).')
    ap.add_argument('bag', help='recording (.mcap, or the directory of a split recording)')
    ap.add_argument('--confidence', type=_confidence, default=DEFAULT_CONFIDENCE,
                    help='joint confidence of the R x L box, in (0, 1) (default 0.95)')
    ap.add_argument('--out', default=None,
                    help='parameter file to write (default: BAG with suffix .plant.yaml)')
    ap.add_argument('--delay', type=int, choices=(0, 1), default=None,
                    help='periods of computation delay of the recorded loop (default: the '
                         'one with the smaller residual)')
    ap.add_argument('--namespace', default=None,
                    help='the suite of a fleet bag to identify (default: every topic)')
    ap.add_argument('--ts', type=_positive, default=None,
                    help='sample period, s (default: from the recorded certificates)')
    ap.add_argument('--fixed-omega', action='store_true',
                    help='hold omega at the nominal value instead of fitting it with R and L')
    a = ap.parse_args(argv)
    # on demand: the bag readers, after the arguments are checked
    from inv_identify.from_bag import identify_bag
    try:
        res = identify_bag(a.bag, namespace=a.namespace, delay=a.delay,
                           confidence=a.confidence, ts=a.ts, fit_omega=not a.fixed_omega)
    except IdentificationError as exc:
        print(f'identify {a.bag}: not identified: {exc}', file=sys.stderr)
        return EXIT_NOT_IDENTIFIED
    except (FileNotFoundError, ValueError, OSError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_ERROR
    for line in format_result(res, a.bag):
        print(line)
    bag = Path(a.bag)
    out = Path(a.out) if a.out else bag.with_name(bag.stem + '.plant.yaml')
    try:
        paramfile.write(res.best, out, source=str(a.bag))
    except OSError as exc:
        print(f'error: cannot write {out}: {exc}', file=sys.stderr)
        return EXIT_ERROR
    print(f'  parameters written to {out} (plant.uncertainty.r_lo ... l_hi, control.delay)')
    return EXIT_OK


if __name__ == '__main__':
    raise SystemExit(main())
