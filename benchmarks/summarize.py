"""Print medians, p95 and ratios from a pytest-benchmark JSON file, and check the targets.

Usage: ``python benchmarks/summarize.py bench.json``
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from convexmpc.errors import ConfigurationError, ConvexMPCError
from convexmpc.io import read_json

#: (benchmark name, target median in microseconds) for our controllers.
TARGETS = {
    "test_lmpc_step_osqp": 100.0,
    "test_ltvmpc_step_osqp": 200.0,
    "test_nlmpc_step_osqp": 500.0,
    "test_nnmpc_step_osqp": 700.0,
    "test_lmpc_step_daqp": 25.0,  # issue #17 (quiet machine)
    # issue #16: NN-MPC in its own closed loop on each plant, plain and offset-free
    **{f"test_nnmpc_own_loop[{plant}-{loop}]": 600.0 for plant in ("rig", "paper") for loop in ("plain", "of")},
}
#: (ours, peer, minimum speed-up) pairs measured in the same run.
RATIOS = [
    ("test_lmpc_step_osqp", "test_lmpc_step_cvxpy_osqp", 10.0),
    ("test_nlmpc_step_osqp", "test_nlmpc_step_casadi_ipopt", 4.0),
]


#: (plain, offset-free, maximum slow-down) pairs (issue #9: 1.5x); the plain step is the
#: peer timed on the same samples in between (``conftest.run_paired``, row "<name> plain").
SLOWDOWNS = [
    (f"test_offset_free_step[{n}-{target}] plain", f"test_offset_free_step[{n}-{target}]", 1.5)
    for target in ("setpoints", "references", "references-l1")
    for n in ("lmpc", "ltvmpc", "nlmpc", "nnmpc")
] + [("test_lmpc_step_daqp_vs_bare plain", "test_lmpc_step_daqp_vs_bare", 1.6)]  # issue #17: ours / bare DAQP loop

#: Loops whose absolute target is read beside a reference loop timed in between in the same run
#: (``conftest.run_paired``: the bare DAQP loop, row "<name> plain").  The exit status follows the
#: absolute targets; the summary also scales each median to the reference's usual speed.
REFERENCED = [f"test_nnmpc_own_loop[{plant}-{loop}]" for plant in ("rig", "paper") for loop in ("plain", "of")]
#: The bare DAQP loop's usual median on this machine (2-core AMD EPYC), microseconds, on the LMPC loop's
#: recorded states (the ``recorded`` fixture): 16.8-20.5 us (median 19.4) in the calm runs of twelve
#: beside the NN-MPC loops on 2026-12-25, 18.4-19.5 us in issue #17's runs; 33-48 us in the slower phases.
REFERENCE_USUAL_US = 19.0


def load_results(path: str | Path) -> tuple[dict[str, Any], dict[str, tuple[float, float, float, int]]]:
    """Read a pytest-benchmark JSON file.

    Parameters
    ----------
    path
        The file written by ``--benchmark-json``.

    Returns
    -------
    data, rows
        The parsed file and, per benchmark name, ``(median, p95, mean, rounds)`` in seconds.

    Raises
    ------
    ConfigurationError
        If the file is missing, unreadable, not JSON (empty or truncated) or lacks the
        fields pytest-benchmark writes; the message names the file.
    """
    file = Path(path)
    data = read_json(file)
    rows: dict[str, tuple[float, float, float, int]] = {}
    try:
        for b in data["benchmarks"]:
            samples = np.asarray(b["stats"].get("data") or [], dtype=float)
            p95 = float(np.percentile(samples, 95)) if samples.size else float("nan")
            rows[str(b["name"])] = (
                float(b["stats"]["median"]),
                p95,
                float(b["stats"]["mean"]),
                int(b["stats"]["rounds"]),
            )
            extra = b.get("extra_info") or {}
            if "peer_median_s" in extra:  # a peer timed in between (conftest.run_paired)
                rows[f"{b['name']} plain"] = (
                    float(extra["peer_median_s"]),
                    float(extra["peer_p95_s"]),
                    float(extra["peer_mean_s"]),
                    int(extra["peer_rounds"]),
                )
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ConfigurationError(
            f"path: {file} is not a pytest-benchmark result (missing or bad field: {exc!r}); "
            "write it with pytest --benchmark-json=PATH"
        ) from exc
    return data, rows


def main(path: str) -> int:
    """Print the summary of the benchmark file ``path``; 0 if every target is met, 1 if not, 2 on a bad file."""
    try:
        data, rows = load_results(path)
    except ConvexMPCError as exc:
        print(f"summarize: error: {exc}", file=sys.stderr)
        return 2
    print(f"machine: {data.get('machine_info', {}).get('cpu', {}).get('brand_raw', '?')}, {data.get('datetime', '')}")
    references = {f"{name} plain": f"{name} reference" for name in REFERENCED}
    width = max([36, *map(len, rows), *map(len, references.values())])
    print(f"{'benchmark':<{width}} {'median us':>10} {'p95 us':>10} {'mean us':>10} {'rounds':>7} {'target us':>10}")
    ok = True
    for name, (med, p95, mean, n) in rows.items():
        tgt = TARGETS.get(name)
        flag = "" if tgt is None else ("  ok" if med * 1e6 <= tgt else "  MISSED")
        ok &= tgt is None or med * 1e6 <= tgt
        label = references.get(name, name)  # the reference loop of a REFERENCED loop, not its plain variant
        print(f"{label:<{width}} {med * 1e6:10.1f} {p95 * 1e6:10.1f} {mean * 1e6:10.1f} {n:7d} {tgt if tgt else '-':>10}{flag}")
    for ours, peer, need in RATIOS:
        if ours in rows and peer in rows:
            ratio = rows[peer][0] / rows[ours][0]
            good = ratio >= need
            ok &= good
            print(f"ratio {peer} / {ours}: {ratio:.1f}x (target >= {need:.0f}x){'' if good else '  MISSED'}")
    for plain, wrapped, limit in SLOWDOWNS:
        if plain in rows and wrapped in rows:
            ratio = rows[wrapped][0] / rows[plain][0]
            good = ratio <= limit
            ok &= good
            print(f"ratio {wrapped} / {plain}: {ratio:.2f}x (target <= {limit:.1f}x){'' if good else '  MISSED'}")
    for name in REFERENCED:
        ref = f"{name} plain"
        if name in rows and ref in rows:
            ratio = rows[name][0] / rows[ref][0]
            usual = ratio * REFERENCE_USUAL_US
            print(
                f"{name}: {rows[name][0] * 1e6:.1f} us beside the bare DAQP loop's {rows[ref][0] * 1e6:.1f} us "
                f"in the same run ({ratio:.1f}x; {usual:.0f} us at its usual {REFERENCE_USUAL_US} us on this machine)"
            )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
