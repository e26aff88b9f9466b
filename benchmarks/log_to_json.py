"""Rebuild a scaling-study JSON from its log (the per-size JSON lines), e.g. of an interrupted run.

Usage: ``python benchmarks/log_to_json.py LOG OUT.json lmpc|nmpc``
"""

from __future__ import annotations

import json
import re
import sys
from typing import Any


def main(log: str, out: str, kind: str) -> int:
    results: list[dict[str, Any]] = []
    names: list[str] = []
    cur: dict[str, Any] | None = None
    head = re.compile(r"nx=(\d+) N=(\d+)" if kind == "lmpc" else r"masses=(\d+) N=(\d+)")
    with open(log) as fh:
        for line in fh:
            m = head.match(line)
            if m:
                a, N = int(m.group(1)), int(m.group(2))
                if kind == "lmpc":
                    nu = max(1, a // 2)
                    cur = {"nx": a, "nu": nu, "N": N, "n_qp_vars": N * (a + nu) + a, "contenders": {}}
                else:
                    nx = 6 * a - 9
                    cur = {"masses": a, "nx": nx, "nu": 3, "N": N, "n_qp_vars": N * (nx + 3) + nx, "contenders": {}}
                results.append(cur)
                continue
            rec = re.match(r"  (\S+): (\{.*\})\s*$", line)
            if rec and cur is not None:
                cur["contenders"][rec.group(1)] = json.loads(rec.group(2))
                if rec.group(1) not in names:
                    names.append(rec.group(1))
                continue
            bad = re.match(r"  (\S+): not built \((.*)\)", line)
            if bad and cur is not None:
                cur["contenders"][bad.group(1)] = {"error": bad.group(2)}
    results = [r for r in results if r["contenders"]]
    if kind == "lmpc":
        title, xkey = "LMPC step time, random stable systems (nu = nx/2), interleaved", "n_qp_vars"
    else:
        title, xkey = "NMPC step time, chain of masses (N = 20), interleaved", "nx"
    with open(out, "w") as fh:
        json.dump({"title": title, "contenders": names, "results": results, "xkey": xkey}, fh, indent=1)
    print(f"{len(results)} sizes, contenders {names}")
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:4]))
