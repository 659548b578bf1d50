"""Deliberate bugs at the wire, each made in a copy of the project and run against the tests
that should catch it (issue 18's table). A bug is killed when those tests fail.

Each bug is a text replacement in one source file, anchored on a snippet that must occur
exactly once: when a refactor moves the anchor the script stops with the file and snippet
rather than reporting a bug that was never made. The copy is imported through PYTHONPATH
(checked before any test runs), so the installed project is never touched.

    python tools/deliberate_bugs.py            # every bug; exit status 0 only if all are killed
    python tools/deliberate_bugs.py --list
    python tools/deliberate_bugs.py --only heading-reversed --keep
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

ROOT = Path(__file__).resolve().parent.parent
IGNORE = shutil.ignore_patterns(".venv", ".git", "mutants", "mutants.log", "__pycache__", ".pytest_cache",
                                ".hypothesis", ".ruff_cache", "*.egg-info", "build")


@dataclass(frozen=True)
class Bug:
    name: str
    what: str
    path: str
    anchor: str
    replacement: str
    tests: tuple[str, ...]
    line: bool = False
    """Replace the whole line holding ``anchor`` by ``replacement`` (lines split on newlines,
    each indented as the anchor's line was)."""
    note: str = ""


BUGS = (
    Bug("covariance-swapped", "ODOMETRY covariance x/y swapped, cross term negated",
        "uwb2mav/mavlink/publisher.py",
        "cov[0], cov[1], cov[6] = float(c[0, 0]), float(c[0, 1]), float(c[1, 1])",
        "cov[0], cov[1], cov[6] = float(c[1, 1]), -float(c[0, 1]), float(c[0, 0])",
        ("tests/test_wire_bridge.py", "tests/test_wire_closed_loop.py")),
    Bug("quaternion-identity", "attitude quaternion in the pose forced to identity",
        "uwb2mav/mavlink/publisher.py",
        "q = euler_to_quaternion(*pose.attitude)", "q = [1.0, 0.0, 0.0, 0.0]",
        ("tests/test_wire_bridge.py", "tests/test_wire_closed_loop.py")),
    Bug("reset-counter-zero", "reset_counter always 0",
        "uwb2mav/mavlink/publisher.py",
        "attitude, reset_counter % 256)", "attitude, 0 * reset_counter)",
        ("tests/test_wire_bridge.py",)),
    Bug("heartbeat-half-hz", "HEARTBEAT at 0.5 Hz instead of 1 Hz",
        "uwb2mav/mavlink/mav.py",
        "args=(beat, 1.0 / heartbeat_hz)", "args=(beat, 2.0 / heartbeat_hz)",
        ("tests/test_wire_bridge.py::test_companion_heartbeat_at_1_hz_and_lost_when_the_bridge_stops",
         "tests/test_wire_closed_loop.py")),
    Bug("heading-reversed", "heading rotation reversed",
        "uwb2mav/mavlink/ned.py",
        "c, s = math.cos(heading_rad), math.sin(heading_rad)", "c, s = math.cos(heading_rad), math.sin(-heading_rad)",
        ("tests/test_wire_bridge.py", "tests/test_wire_closed_loop.py")),
    Bug("calibration-slope-dropped", "calibration slope dropped",
        "uwb2mav/solver/calibration.py",
        "return (distance_m - cal.intercept) / cal.slope", "return distance_m - cal.intercept",
        ("tests/test_calibration_slopes.py", "tests/test_report_truth.py")),
    Bug("mirror-published", "publishing MIRROR-flagged poses",
        "uwb2mav/bridge.py",
        "if not solution.success or not solution.good(v.node):",
        "if not solution.success or solution.positions[v.node][0] != solution.positions[v.node][0]:",
        ("tests/test_wire_bridge.py::test_mirror_flagged_node_gets_nothing",
         "tests/test_wire_bridge.py::test_heading_height_attitude_and_covariance_on_the_wire")),
    Bug("watchdog-never-reconnects", "watchdog never escalating to a reconnect",
        "uwb2mav/ble/acquisition.py",
        "if now - resubscribed_at >= timeout:",
        "if False:  # deliberate bug: a stall after the resubscribe is never escalated",
        ("tests/test_transport_contract.py", "tests/test_record.py", "tests/test_bumble_record.py",
         "-k", "reconnect or stall or hung or watchdog"),
        line=True),
)


class AnchorError(SystemExit):
    pass


def apply(bug: Bug, root: Path) -> None:
    path = root / bug.path
    if not path.exists():
        raise AnchorError(f"{bug.name}: {bug.path} does not exist (moved?)")
    text = path.read_text()
    count = text.count(bug.anchor)
    if count != 1:
        raise AnchorError(f"{bug.name}: anchor found {count} times (need exactly 1) in {bug.path}:\n    {bug.anchor}")
    if not bug.line:
        path.write_text(text.replace(bug.anchor, bug.replacement))
        return
    lines = text.splitlines(keepends=True)
    k = next(i for i, line in enumerate(lines) if bug.anchor in line)
    indent = lines[k][: len(lines[k]) - len(lines[k].lstrip())]
    lines[k] = "".join(f"{indent}{new}\n" for new in bug.replacement.splitlines())
    path.write_text("".join(lines))


def _env(root: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = f"{root}{os.pathsep}{env.get('PYTHONPATH', '')}"
    env.pop("MUTANT_UNDER_TEST", None)
    return env


def check_imports(root: Path) -> None:
    out = subprocess.run([sys.executable, "-c", "import uwb2mav, sitl; print(uwb2mav.__file__); print(sitl.__file__)"],
                         cwd=root, env=_env(root), capture_output=True, text=True, check=True).stdout.split()
    if not all(Path(p).resolve().is_relative_to(root.resolve()) for p in out):
        raise SystemExit(f"the copy is not what gets imported: {out}")


def run_tests(root: Path, tests: tuple[str, ...], timeout_s: float) -> tuple[str, float, str]:
    start = time.monotonic()
    try:
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-rf", "-p", "no:cacheprovider", *tests],
                              cwd=root, env=_env(root), capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return "killed (timeout)", time.monotonic() - start, ""
    took = time.monotonic() - start
    lines = proc.stdout.strip().splitlines()
    failed = [line[:300] for line in lines if line.startswith("FAILED")]
    last = "; ".join([lines[-1], *failed]) if lines else proc.stderr.strip()[-300:]
    outcome = {0: "survived", 1: "killed", 5: "no tests"}.get(proc.returncode, f"error (pytest {proc.returncode})")
    return outcome, took, last


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--only", action="append", help="bug name (repeatable); default all")
    p.add_argument("--list", action="store_true")
    p.add_argument("--keep", action="store_true", help="keep the patched copies")
    p.add_argument("--no-baseline", action="store_true", help="skip the unpatched run of the same tests")
    p.add_argument("--timeout", type=float, default=900.0, help="per bug, seconds")
    args = p.parse_args(argv)
    bugs = [b for b in BUGS if not args.only or b.name in args.only]
    if args.list:
        for b in bugs:
            print(f"{b.name:28} {b.what}\n{'':28} {b.path}: {b.anchor}\n{'':28} tests: {' '.join(b.tests)}")
        return 0
    if args.only and len(bugs) != len(args.only):
        raise SystemExit(f"unknown bug name in {args.only}; --list shows them")
    work = Path(tempfile.mkdtemp(prefix="uwb2mav-bugs-"))
    results = []
    try:
        for bug in bugs:  # every anchor first: fail before spending minutes on tests
            probe = work / "probe"
            probe.mkdir(parents=True, exist_ok=True)
            (probe / bug.path).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / bug.path, probe / bug.path)
            apply(bug, probe)
        shutil.rmtree(work / "probe")
        if not args.no_baseline:
            base = work / "baseline"
            shutil.copytree(ROOT, base, ignore=IGNORE)
            check_imports(base)
            for bug in bugs:
                outcome, took, last = run_tests(base, bug.tests, args.timeout)
                if outcome != "survived" and not (outcome == "no tests" and bug.note):
                    raise SystemExit(f"baseline: the tests of {bug.name} do not pass unpatched ({outcome}): {last}")
                print(f"baseline {bug.name}: passes ({took:.0f} s)", flush=True)
        for bug in bugs:
            copy = work / bug.name
            shutil.copytree(ROOT, copy, ignore=IGNORE)
            apply(bug, copy)
            check_imports(copy)
            outcome, took, last = run_tests(copy, bug.tests, args.timeout)
            results.append((bug, outcome, took, last))
            print(f"{bug.name}: {outcome} in {took:.0f} s ({last})", flush=True)
            if not args.keep:
                shutil.rmtree(copy)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"copies kept in {work}")
    print("\n| deliberate bug | tests | result | seconds |\n|---|---|---|---|")
    for bug, outcome, took, _ in results:
        print(f"| {bug.what} | {' '.join(bug.tests)} | {outcome} | {took:.0f} |")
    for bug, outcome, _, _ in results:
        if bug.note and not outcome.startswith("killed"):
            print(f"\n{bug.name}: {bug.note}")
    killed = sum(1 for _, outcome, _, _ in results if outcome.startswith("killed"))
    print(f"\n{killed} of {len(results)} killed")
    return 0 if killed == len(results) else 1


if __name__ == "__main__":
    sys.exit(main())
