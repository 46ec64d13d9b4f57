"""The stable stiffness the design study predicts, against the servo loop's own boundary.

For each mechanism damping b and loop rate, the design study's bound K = 2b/T (Colgate and
Brown 1994; no virtual damping) and the boundary the real `ServoLoop` shows on the simulated
device: the stiffness of a linear virtual wall, found by bisection, between a wall the pressing
finger settles on and one whose contact swings on (it gained energy). It prints both and their
ratio (target: within 20%). Then the loop's rate: the observed boundary at 4 kHz against the
one at 1 kHz, for each damping, beside the bound's ratio (4: K scales with the rate).

Run: python bench/stability.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from walls import OSCILLATING_M, boundary

from tchi_web.design import Design, stable_stiffness

PUSH_N = 6.0
"""The pressing finger's force on the wall, N (its 300 N/m hold 20 mm past the wall)."""


def main() -> None:
    print("mechanism damping b, loop rate: predicted 2b/T, observed boundary (bisection), ratio")
    observed = {}
    for b, rate in (
        (2.0, 1000.0),
        (4.0, 1000.0),
        (8.0, 1000.0),
        (8.0, 500.0),
        (8.0, 2000.0),
        (2.0, 4000.0),
        (4.0, 4000.0),
        (8.0, 4000.0),
    ):
        predicted = stable_stiffness(Design(damping_ns_per_m=b, rate_hz=rate))
        assert predicted is not None
        observed[b, rate] = boundary(b, rate, 0.3 * predicted, 3.0 * predicted)
        print(
            f"  b {b:4.1f} N·s/m, {rate:6.0f} Hz: predicted {predicted:8.0f} N/m, observed "
            f"{observed[b, rate]:8.0f} N/m, ratio {observed[b, rate] / predicted:.2f}"
        )
    print("the rate: observed boundary at 4 kHz over the one at 1 kHz (the bound's ratio: 4)")
    for b in (2.0, 4.0, 8.0):
        bound = stable_stiffness(Design(damping_ns_per_m=b, rate_hz=4000.0))
        assert bound is not None
        depth = PUSH_N / bound  # the finger's depth into a wall at the bound, m
        unresolved = (
            f" (unresolved: at the bound the finger is {1e6 * depth:.0f} µm deep, under the "
            f"{1e6 * OSCILLATING_M:.0f} µm swing that marks an unstable wall)"
            if depth < OSCILLATING_M
            else ""
        )
        print(f"  b {b:4.1f} N·s/m: {observed[b, 4000.0] / observed[b, 1000.0]:.2f}{unresolved}")


if __name__ == "__main__":
    main()
