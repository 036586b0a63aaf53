"""``lgbnd replay FILE.mcap [--checkpoint DIR]`` and ``lgbnd log info FILE.mcap``."""

from __future__ import annotations

import json
import sys


def cmd_replay(args) -> None:
    from lgbnd_service.replay import replay

    report = replay(args.file, checkpoint=args.checkpoint, device=args.device)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print_report(report, args.checkpoint)
    if args.strict and not report.strict_ok:
        sys.exit(1)


def print_report(report, checkpoint: str | None) -> None:
    """The replay report as tables: one row per predict, then per plan request; "same" is yes / no for a
    replayed request and "-" for one the service answered with an error (not re-run)."""
    fmt = lambda v: "-" if v is None else f"{v:.3g}"  # noqa: E731
    mark = lambda v: "-" if v is None else "ok" if v else "DIFF"  # noqa: E731
    same = lambda i: "-" if i.identical is None else "yes" if i.identical else "no"  # noqa: E731
    note = lambda i: f"  {i.error}" if i.error else ""  # noqa: E731
    if checkpoint:
        logged = sorted({i.logged_model for i in report.items if i.logged_model})
        print(f"replayed with --checkpoint {checkpoint}; the log names {', '.join(logged) or 'no model'}")
    width = max([14, *(len(str(i.model or "-")) for i in report.items)])
    predicts = [i for i in report.items if i.endpoint == "predict"]
    plans = [i for i in report.items if i.endpoint == "plan"]
    if predicts:
        print(f"{'request':<34} {'status':<14} {'model':<{width}} {'heightmap':>10} {'cloud':>10} {'steps':>10} "
              f"{'poses':>10} roi  same")
    for i in predicts:
        print(f"{i.request_id:<34} {i.status:<14} {str(i.model or '-'):<{width}} {fmt(i.heightmap_max_abs):>10} "
              f"{fmt(i.cloud_max_abs):>10} {fmt(i.steps_max_abs):>10} {fmt(i.poses_max_abs):>10} "
              f"{mark(i.roi_sizes_equal):<4} {same(i)}{note(i)}")
    if plans:
        print(f"{chr(10) if predicts else ''}{'plan request':<34} {'status':<14} {'model':<{width}} {'verdict':<7} "
              f"{'trajectory':<10} {'score':>10} {'poses':>10} same")
    for i in plans:
        print(f"{i.request_id:<34} {i.status:<14} {str(i.model or '-'):<{width}} {mark(i.verdict_same):<7} "
              f"{mark(i.trajectory_same):<10} {fmt(i.score_max_abs):>10} {fmt(i.poses_max_abs):>10} {same(i)}{note(i)}")
    for what, items in (("predict", predicts), ("plan", plans)):
        if items:
            n = sum(i.status == "compared" for i in items)
            errors = sum(i.status == "logged-error" for i in items)
            print(f"{len(items)} {what} requests, {n} replayed, {sum(bool(i.identical) for i in items)} identical"
                  + (f", {errors} answered with an error (not re-run)" if errors else "")
                  + " (max abs differences in metres)")
    if report.skipped:
        what = ", ".join(f"{k} {e}" for e, k in sorted(report.skipped.items()))
        print(f"skipped {what} request(s): replay re-runs predict and plan requests")


def cmd_log_info(args) -> None:
    from lgbnd_service.session_log import summarize

    info = summarize(args.file)
    if args.json:
        print(json.dumps(info, indent=2))
        return
    print(f"{info['path']}: {info['bytes']} bytes, session {info.get('session_id', '?')}, "
          f"{'finished' if info['finished'] else 'NOT finished (recovered complete chunks)'}")
    if info.get("start_ns") is not None:
        print(f"time: {utc(info['start_ns'])} .. {utc(info['end_ns'])} ({(info['end_ns'] - info['start_ns']) / 1e9:.3f} s)")
    for topic, t in info.get("topics", {}).items():
        print(f"  {topic:<32} {t['messages']:>6}  {t.get('schema') or ''}")
    if info.get("outcomes"):
        print(outcome_lines(info["outcomes"]))


def utc(ns: int) -> str:
    """A log time (ns since the Unix epoch) as UTC, to the millisecond."""
    from datetime import datetime, timezone

    return datetime.fromtimestamp(ns / 1e9, timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def outcome_lines(o: dict) -> str:
    """The reported plan outcomes of a log, in mm (``session_log.outcome_summary``)."""
    mm = lambda v: "-" if v is None else f"{v * 1000:.2f} mm"  # noqa: E731
    worse = o["made_worse"]
    return (f"outcomes: {o['count']} reported; mean prediction error {mm(o['mean_prediction_error'])}; "
            f"mean gain predicted {mm(o['mean_predicted_gain'])}, observed {mm(o['mean_observed_gain'])}\n"
            f"  made the terrain worse: {len(worse)}{(' (' + ', '.join(map(str, worse)) + ')') if worse else ''}")


def register_replay(subparsers) -> None:
    from lgbnd.cli.options import device_option

    p = subparsers.add_parser("replay", help="re-run the predict requests of an MCAP session log and compare")
    p.add_argument("file", help="session log (.mcap)")
    p.add_argument("--checkpoint", help="checkpoint folder to replay against (default: the service's model registry)")
    device_option(p, default=None, help="where the models run: cpu, cuda or cuda:N (an error where CUDA is not "
                  "available), auto; default env LGBND_DEVICE, else cpu. A log written on another device can differ by float "
                  "rounding")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--strict", action="store_true",
                   help="exit 1 unless every request was replayed and its outputs are identical (requests the "
                        "service answered with an error are not re-run, and shown as same '-')")
    p.set_defaults(func=cmd_replay)


def register_log(subparsers) -> None:
    log = subparsers.add_parser("log", help="session logs")
    logsub = log.add_subparsers(dest="log_command", required=True)
    info = logsub.add_parser("info", help="topics, message counts and time range of a session log, and the plan "
                             "outcomes reported in it")
    info.add_argument("file")
    info.add_argument("--json", action="store_true")
    info.set_defaults(func=cmd_log_info)
