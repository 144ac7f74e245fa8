"""Add the quick tier's slowest tests to tests/timed_slow.txt (read by conftest.py, which marks them slow).

    python -m pytest -m "not slow" -n 2 --durations=0 -p no:cacheprovider > quick.log
    python tests/tier.py quick.log [--seconds 2.0]

Each test's setup, call and teardown times are summed; those at or over ``--seconds`` join the
list (entries already there stay: they no longer run in the quick tier, so a new log cannot
time them). The full suite (.ci/run) runs every test whatever the list says.
"""

import argparse
import collections
import pathlib
import re

LIST = pathlib.Path(__file__).with_name("timed_slow.txt")
LINE = re.compile(r"^(\d+(?:\.\d+)?)s (?:call|setup|teardown)\s+(\S+)")


def read(path: pathlib.Path) -> list[str]:
    if not path.exists():
        return []
    return [s for s in (x.strip() for x in path.read_text().splitlines()) if s and not s.startswith("#")]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", help="the output of a pytest run with --durations=0")
    ap.add_argument("--seconds", type=float, default=2.0, help="the threshold per test (default 2.0)")
    args = ap.parse_args(argv)
    total = collections.Counter()
    for line in pathlib.Path(args.log).read_text().splitlines():
        m = LINE.match(line)
        if m:
            total[m.group(2)] += float(m.group(1))
    if not total:
        ap.error(f"{args.log}: no durations (run pytest with --durations=0)")
    old = read(LIST)
    new = sorted(set(old) | {k for k, v in total.items() if v >= args.seconds})
    head = ["# Tests of the quick tier that took 2 s or more on the 2-core development machine (setup, call and",
            "# teardown summed): conftest.py marks them slow, so `pytest -m \"not slow\"` skips them; the full suite",
            "# runs them. Regenerate (adds to this list): see tests/tier.py."]
    LIST.write_text("\n".join(head + new) + "\n")
    print(f"{LIST}: {len(new)} tests ({len(new) - len(old)} added)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
