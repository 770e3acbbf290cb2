"""Read a junit report of SB3's suite and compare MBPO's outcomes with SAC's baseline.

Prints one line per test (``PASS``/``FAIL``/``SKIP``/``REFUSED``) and the totals. With
``--algo SAC`` it writes the baseline (the ids of the tests SAC passes). With ``--algo MBPO``
it exits 1 when a test in the baseline does not pass, unless the test is listed in the
refusals file and failed with MBPO's refusal message.
"""

from __future__ import annotations

import argparse
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

REFUSAL_MESSAGE = "MBPO's dynamics model needs a flat numeric state"


def outcomes(report: Path) -> dict[str, tuple[str, str]]:
    """``{test id: (outcome, message)}`` with outcome ``pass``, ``fail`` or ``skip``."""
    out: dict[str, tuple[str, str]] = {}
    for case in ET.parse(report).getroot().iter("testcase"):
        module = case.get("classname", "").replace(".", "/")
        # parametrised ids name the class: MBPO's runs read "[...-MBPO]" where SAC's read "SAC"
        test_id = f"{module}.py::{case.get('name')}".replace("MBPO", "SAC")
        outcome, message = "pass", ""
        for child in case:
            if child.tag in ("failure", "error"):
                outcome, message = "fail", (child.get("message") or "") + (child.text or "")
            elif child.tag == "skipped":
                outcome, message = "skip", child.get("message") or ""
        out[test_id] = (outcome, message)
    return out


def read_ids(path: Path) -> list[str]:
    if not path.is_file():
        return []
    lines = (line.split("#")[0].strip() for line in path.read_text().splitlines())
    return [line for line in lines if line]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("report", type=Path)
    parser.add_argument("--algo", default="MBPO")
    parser.add_argument("--version", required=True)
    parser.add_argument("--baseline", type=Path, required=True)
    parser.add_argument("--refusals", type=Path, required=True)
    args = parser.parse_args(argv)
    results = outcomes(args.report)
    if not results:
        print(f"no test results in {args.report}: see the pytest log beside it")
        return 1
    counts = {"pass": 0, "fail": 0, "skip": 0}
    for outcome, _ in results.values():
        counts[outcome] += 1
    if args.algo.upper() == "SAC":
        for test_id, (outcome, _) in sorted(results.items()):
            print(f"{outcome.upper():7s} {test_id}")
        passed = sorted(t for t, (o, _) in results.items() if o == "pass")
        args.baseline.write_text(
            f"# SB3 {args.version}: the tests exercising SAC that SAC passes ({len(passed)})\n"
            + "".join(f"{t}\n" for t in passed)
        )
        print(f"SAC: {counts['pass']} passed, {counts['fail']} failed, {counts['skip']} skipped;")
        print(f"baseline written to {args.baseline}")
        return 0
    baseline = read_ids(args.baseline)
    if not baseline:
        print(f"no baseline {args.baseline}: run `tests/sb3_suite/run.sh SAC` first")
        return 1
    refusals = set(read_ids(args.refusals))
    bad, refused, passed = [], [], []
    for test_id in baseline:
        outcome, message = results.get(test_id, ("missing", ""))
        if outcome == "pass":
            label = "PASS"
            passed.append(test_id)
        elif test_id in refusals and outcome == "fail" and REFUSAL_MESSAGE in message:
            label = "REFUSED"
            refused.append(test_id)
        else:
            label = outcome.upper()
            bad.append(test_id)
        print(f"{label:7s} {test_id}")
    print(
        f"MBPO in place of SAC (SB3 {args.version}): {len(passed)} of the {len(baseline)} tests "
        f"SAC passes pass, {len(refused)} refused with the documented message "
        f"(image / discrete observations), {len(bad)} fail"
    )
    for test_id in bad:
        print(f"  FAILED {test_id}: {results.get(test_id, ('missing', ''))[1][:300]!r}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
