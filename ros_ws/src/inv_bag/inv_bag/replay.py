"""./run replay BAG: republish a recorded run, or re-check it.

Modes (see docs/replay.md):

* ``./run replay BAG [--rate X | --fast]``: republish every recorded topic as
  raw CDR with its original type and a QoS compatible with the recorded
  publishers (reliability, durability, history depth from the channel's
  ``offered_qos_profiles``), paced by the recorded ``log_time`` (``--rate X``:
  X times faster; ``--fast``: as fast as possible). Prints progress and the
  counts per topic.
* ``--recertify``: every recorded admission decision re-run through the
  certificate (:func:`inv_bag.recertify.recertify`); ``--audit``: also the
  violation, control-law and switching checks (:func:`inv_bag.audit.audit`).
  Exit 1 on any mismatch. Nothing is published in these modes. A fleet bag (one suite
  per inverter namespace) is checked suite by suite, decoded in one pass;
  ``--namespace NS`` checks (or republishes) only the suite in NS.
* ``--recover OUT``: write a valid bag of every readable message of a
  (truncated) bag to OUT (:func:`inv_bag.integrity.recover`).

Exit status: 0 success, 1 a check failed, 2 usage or I/O error, 3 truncated bag.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import threading
import time
from pathlib import Path

import yaml

from inv_bag.bagdata import load_run, load_runs, suite_namespaces
from inv_bag.integrity import TruncatedBagError, open_bag, recover
from inv_bag.split_bag import bag_files
from inv_ros.topics import suite_topics

__all__ = ['main', 'qos_from_metadata', 'replay']

EXIT_OK, EXIT_MISMATCH, EXIT_ERROR, EXIT_TRUNCATED = 0, 1, 2, 3


def qos_from_metadata(text: str):
    """An rclpy QoSProfile compatible with every recorded publisher of a channel.

    ``text`` is the channel's ``offered_qos_profiles`` YAML. Reliable only if every
    recorded publisher was reliable; transient-local only if every one was; depth the
    largest recorded (at least 1000, so a burst is not cut). No profile: reliable,
    volatile, depth 1000 (what the suite's subscribers ask for).
    """
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    try:
        profiles = yaml.safe_load(text or '[]') or []
    except yaml.YAMLError:
        profiles = []
    profiles = [p for p in profiles if isinstance(p, dict)]
    rel = ReliabilityPolicy.RELIABLE
    dur = DurabilityPolicy.VOLATILE
    depth = 1000
    if profiles:
        if any(str(p.get('reliability')) == 'best_effort' for p in profiles):
            rel = ReliabilityPolicy.BEST_EFFORT
        if all(str(p.get('durability')) == 'transient_local' for p in profiles):
            dur = DurabilityPolicy.TRANSIENT_LOCAL
        depth = max([depth] + [int(p.get('depth') or 0) for p in profiles])
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=rel,
                      durability=dur)


def _message_class(type_name: str):
    pkg, ns, name = type_name.split('/')
    return getattr(importlib.import_module(f'{pkg}.{ns}'), name)


def replay(path, *, rate: float | None = 1.0, topics=None, wait_s: float = 1.0,
           context=None, log=print, progress_s: float = 1.0, stop: threading.Event | None = None
           ) -> dict:
    """Republish a complete recording; returns {topic: messages published}.

    Parameters
    ----------
    path : path or sequence of paths
        One ``.mcap``, the directory of a split recording, or its files in order;
        the files are published one after the other on one timeline.
    rate : float or None
        Speed factor on the recorded log_time (None: as fast as possible).
    topics : iterable of str, optional
        Only these topics (default: all).
    wait_s : float
        Wait up to this long (s) for every topic to have a subscriber before starting.
    context : rclpy.Context, optional
        Use this (initialised) context; default: a new one, shut down at the end.
    stop : threading.Event, optional
        Set it to stop early.

    Raises
    ------
    TruncatedBagError, FileNotFoundError, ValueError
        From :func:`inv_bag.integrity.open_bag`.
    """
    import rclpy      # on demand: the check modes (--recertify, --audit) need no ROS

    own = context is None
    files = bag_files(path)
    bags = []
    try:
        for f in files:                  # every file is checked before anything is sent
            bags.append(open_bag(f))
    except BaseException:
        for b in bags:
            b.close()
        raise
    try:
        if own:
            context = rclpy.Context()
            rclpy.init(context=context)
        node = rclpy.create_node('replay', context=context)
        try:
            chans, types, counts = {}, {}, {}
            for b in bags:
                for c in b.summary.channels.values():
                    chans.setdefault(c.topic, c)
                for t, ty in b.topics().items():
                    types.setdefault(t, ty)
                for t, n in b.counts().items():
                    counts[t] = counts.get(t, 0) + n
            want = [t for t in sorted(chans) if topics is None or t in set(topics)]
            pubs = {}
            for t in want:
                try:
                    cls = _message_class(types[t])
                except (ImportError, AttributeError, ValueError):
                    log(f'replay: skipping {t}: type {types[t]!r} is not importable here')
                    continue
                pubs[t] = node.create_publisher(
                    cls, t, qos_from_metadata(chans[t].metadata.get('offered_qos_profiles', '')))
            total = sum(counts.get(t, 0) for t in pubs)
            deadline = time.monotonic() + max(0.0, wait_s)
            while time.monotonic() < deadline and \
                    not all(p.get_subscription_count() > 0 for p in pubs.values()):
                time.sleep(0.01)
            unmatched = [t for t, p in pubs.items() if p.get_subscription_count() == 0]
            speed = 'as fast as possible' if rate is None else f'at {rate:g}x the recorded timing'
            log(f'replay: {path}: {total} messages on {len(pubs)} topics, {speed}'
                + (f' (no subscriber yet on {", ".join(unmatched)})' if unmatched else ''))
            sent = {t: 0 for t in pubs}
            t0_wall = time.monotonic()
            t0_log = None
            next_report = t0_wall + progress_s
            n = 0
            for topic, _type, log_ns, _pub_ns, data in _messages(bags, list(pubs)):
                if stop is not None and stop.is_set():
                    log('replay: stopped early')
                    break
                if rate is not None:
                    if t0_log is None:
                        t0_log = log_ns
                    due = t0_wall + (log_ns - t0_log) * 1e-9 / rate
                    delay = due - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                pubs[topic].publish(data)
                sent[topic] += 1
                n += 1
                now = time.monotonic()
                if progress_s > 0 and now >= next_report:
                    log(f'replay: {n}/{total} messages ({100.0 * n / max(total, 1):.0f} %), '
                        f'{now - t0_wall:.1f} s')
                    next_report = now + progress_s
            dt = time.monotonic() - t0_wall
            log(f'replay: published {n} of {total} messages in {dt:.2f} s')
            for t in sorted(sent):
                log(f'  {t:28s} {sent[t]:8d} / {counts.get(t, 0)}')
            return sent
        finally:
            node.destroy_node()
    finally:
        for b in bags:
            b.close()
        if own and context is not None:
            rclpy.try_shutdown(context=context)


def _messages(bags, topics):
    """Messages of every file in turn (each file in log-time order)."""
    for b in bags:
        yield from b.messages(topics)


def _suite_selection(counts: dict, namespace):
    """The suites to check: ``[None]`` (the whole bag as one suite, as recorded by
    ``./run demo`` or ``./run up``), or the namespaces of a fleet bag's suites (all, or
    ``namespace`` only). ValueError: ``namespace`` holds no suite in the bag."""
    found = suite_namespaces(counts)
    if namespace is not None:
        ns = '/' + namespace.strip('/')
        if ns not in found:
            raise ValueError(f'no suite in namespace {ns} in this bag (its suites: '
                             f'{", ".join(found) or "none"})')
        return [ns]
    return found if len(found) > 1 else [None]


def _check(path, *, do_audit: bool, tol: float, out, keys=None, namespace=None) -> int:
    files = bag_files(path)
    counts: dict = {}
    for f in files:
        with open_bag(f) as bag:         # says clearly if a file is truncated
            for t, n in bag.counts().items():
                counts[t] = counts.get(t, 0) + n
    where = str(path) if len(files) == 1 else f'{path} ({len(files)} files)'
    print(f'{where}: ' + ', '.join(f'{t} {n}' for t, n in sorted(counts.items())), file=out)
    sel = _suite_selection(counts, namespace)
    if sel == [None]:
        return _check_run(load_run(path), where, do_audit=do_audit, tol=tol, out=out,
                          keys=keys)
    # a fleet bag: each inverter's suite on its own (run ids and steps are per suite),
    # decoded in one pass over the file
    if namespace is None:
        print(f'{where}: a fleet bag of {len(sel)} suites ({", ".join(sel)}): each checked '
              'on its own (one with --namespace NS)', file=out)
    failed = []
    for i, (ns, run) in enumerate(load_runs(path, sel).items()):
        print(f'\n== suite {ns} ({i + 1} of {len(sel)}) ==', file=out)
        if _check_run(run, f'{where} {ns}', do_audit=do_audit, tol=tol, out=out,
                      keys=keys) != EXIT_OK:
            failed.append(ns)
    word = 'audit' if do_audit else 'recertify'
    print(f'\n{word} of {len(sel)} suites: '
          + (f'FAILED: {", ".join(failed)}' if failed else 'every suite PASSED'), file=out)
    return EXIT_MISMATCH if failed else EXIT_OK


def _check_run(run, where, *, do_audit: bool, tol: float, out, keys=None) -> int:
    """Re-certify (and audit) one suite's decoded run; exit status."""
    # the checks load inv_certificate (0.7 s): only when a bag is checked, not to republish
    # on demand: the certificate (numpy, scipy, cvxpy: about 0.4 s) only when a run is checked
    from inv_bag.audit import audit
    from inv_bag.recertify import recertify
    for note in run.notes:
        print(f'{where}: {note}', file=out)
    if run.undecodable:                  # malformed messages that were on the wire
        print(f'{where}: messages their own schema does not decode (malformed, skipped): '
              + ', '.join(f'{t} {n}' for t, n in sorted(run.undecodable.items())), file=out)
    rc = recertify(run.decisions, tol=tol)
    print(rc, file=out)
    ok = rc.ok
    ok &= _check_envelopes(run, out)
    if do_audit:
        au = audit(run)
        print(au, file=out)
        ok &= au.ok
    if keys is not None:                 # signatures, with keys given out of band
        from inv_bag.signatures import audit_signatures   # on demand: cryptography, with --keys
        sa = audit_signatures(run, keys[0], keys[1])
        print(sa.summary(), file=out)
        for line in unverified_requests(run, sa):
            print(line, file=out)
        ok &= sa.ok
    return EXIT_OK if ok else EXIT_MISMATCH


def unverified_requests(run, sa) -> list:
    """One line per recorded request whose signature does not verify: its sequence number,
    setpoint, certificate and why (the signature summary only counts them).

    ``sa`` is the :class:`inv_auth.signature_audit.SignatureAudit` of ``run``; its request items are
    numbered in the order of the run's decisions that carry a request's signed fields.
    """
    signed = [d for d in run.decisions if d.get('auth') is not None]
    out = []
    for i in sa.items:
        if i.kind != 'request' or i.verified:
            continue
        d = signed[i.index] if 0 <= i.index < len(signed) else None
        if d is None:
            out.append(f'  request #{i.index}: {i.code}: {i.reason}')
            continue
        op = (d['auth'] or {}).get('reservation_op') or ''
        what = f'{op} of {d["auth"].get("txn_id")}' if op else 'request'
        out.append(f'  {what} #{d["seq"]} [{float(d["p"]):g}, {float(d["q"]):g}]'
                   f'{" (" + d["cert_id"] + ")" if d.get("cert_id") else ""}'
                   f'{", applied" if i.applied else ""}: {i.code}: {i.reason}')
    return out


def _namespace_topics(path, namespace, topics=None) -> list:
    """The recorded topics of the suite in ``namespace`` (of ``topics`` if given).
    ValueError: no suite there."""
    counts: dict = {}
    for f in bag_files(path):
        with open_bag(f) as bag:
            counts.update(bag.counts())
    (ns,) = _suite_selection(counts, namespace)
    mine = [t for t in suite_topics(ns) if t in counts]
    return [t for t in mine if topics is None or t in set(topics)]


def _check_envelopes(run, out) -> bool:
    """The grid-envelope flags recomputed from the bag equal the recorded ones."""
    from inv_bag.audit import envelope_flags   # inv_certificate (0.7 s): only when checked
    if not any(getattr(d.get('certificate'), 'envelope', None) for d in run.decisions):
        return True
    mine = envelope_flags(run)
    recorded = run.decisions[-1].get('envelope_broken', []) if run.decisions else []
    # the recorded list is cumulative up to the last decision: later breaks are not in it
    errors = sum(1 for d in run.diagnostics if d['level'] == 2)
    print(f'grid envelope: recorded flags {recorded or "none"}, recomputed from the bag '
          f'{mine or "none"}; /diagnostics ERROR messages: {errors}', file=out)
    ok = set(recorded) <= set(mine)
    if not ok:
        print(f'grid envelope: FAILED: recorded flags {sorted(set(recorded) - set(mine))} are '
              f'not reproduced from the recorded V_G', file=out)
    return ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog='./run replay', description=__doc__.splitlines()[0])
    ap.add_argument('bag', nargs='+',
                    help='recorded .mcap, the directory of a split recording, or its files')
    speed = ap.add_mutually_exclusive_group()
    speed.add_argument('--rate', type=float, default=1.0,
                       help='speed factor on the recorded timing (default 1)')
    speed.add_argument('--fast', action='store_true', help='publish as fast as possible')
    ap.add_argument('--topics', nargs='+', metavar='TOPIC', help='republish only these topics')
    ap.add_argument('--namespace', metavar='NS', default=None,
                    help="only the suite in namespace NS of a fleet bag (e.g. /inv2): check "
                         "it, or republish only its topics; default: every suite, each "
                         "checked on its own")
    ap.add_argument('--wait', type=float, default=1.0, metavar='S',
                    help='wait up to S s for a subscriber on every topic before starting')
    ap.add_argument('--recertify', action='store_true',
                    help='re-run every recorded admission decision through the certificate')
    ap.add_argument('--audit', action='store_true',
                    help='--recertify, and check violations, the control law and switching')
    ap.add_argument('--tol', type=float, default=1e-6, help='recertify tolerance on U, V')
    ap.add_argument('--keys', metavar='DIR', default=None,
                    help='with --audit: verify the signature of every applied setpoint (and '
                         'the requests) with DIR/admission.pub and DIR/trusted/*.pub')
    ap.add_argument('--admission-pub', metavar='FILE', action='append', default=[],
                    help='with --audit: an admission public key (repeatable)')
    ap.add_argument('--operator-pub', metavar='FILE', action='append', default=[],
                    help='with --audit: a requester (operator, dispatcher) public key '
                         '(repeatable)')
    ap.add_argument('--recover', metavar='OUT',
                    help='write a valid bag of every readable message to OUT')
    args = ap.parse_args(argv)
    if not (args.rate > 0):
        ap.error(f'--rate must be > 0, got {args.rate}')

    path = [Path(b) for b in args.bag]
    if len(path) == 1:
        path = path[0]
    try:
        if args.recover:
            if not isinstance(path, Path) or path.is_dir():
                print(f'error: --recover takes one .mcap file, got {args.bag}: recover each '
                      'file of a split recording on its own', file=sys.stderr)
                return EXIT_ERROR
            rep = recover(path, args.recover)
            print(rep)
            if rep.message_count == 0:
                print(f'error: nothing readable to recover in {path} ({rep.stopped}); '
                      f'{args.recover} was not written', file=sys.stderr)
                return EXIT_ERROR
            print(f'recovered bag written: {args.recover}')
            return EXIT_OK
        keys = None
        if args.keys or args.admission_pub or args.operator_pub:
            if not args.audit:
                print('error: --keys/--admission-pub/--operator-pub go with --audit',
                      file=sys.stderr)
                return EXIT_ERROR
            from inv_bag.signatures import audit_keys   # on demand: cryptography, with --keys
            keys = audit_keys(args.keys, args.admission_pub, args.operator_pub)
        if args.recertify or args.audit:
            return _check(path, do_audit=args.audit, tol=args.tol, out=sys.stdout, keys=keys,
                          namespace=args.namespace)
        topics = args.topics
        if args.namespace is not None:
            topics = _namespace_topics(path, args.namespace, topics)
        replay(path, rate=None if args.fast else args.rate, topics=topics, wait_s=args.wait)
        return EXIT_OK
    except TruncatedBagError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_TRUNCATED
    except (FileNotFoundError, ValueError, OSError) as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        return EXIT_ERROR


if __name__ == '__main__':
    raise SystemExit(main())
