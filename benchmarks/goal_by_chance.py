"""How often a run's paths pass within the success radius of their episodes' goals. Prints figures only.

    python benchmarks/goal_by_chance.py RUN.h5 [--radius 1.0]

For a no-goal run (`eval --task nogoal`) of the benchmark's starts, the episodes whose driven path came within
`--radius` metres (sim.success_radius) of the goal the point- and image-goal tasks give them: how often the
no-goal policy reaches those goals by chance. A no-goal episode ends at its first contact, where a goal task
drives on, so this counts fewer such passes than a goal task's rules would.
"""

from __future__ import annotations

import argparse


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("--radius", type=float, default=1.0)
    args = ap.parse_args()

    import numpy as np

    from navcmpo.eval.results import read_results

    records, attrs = read_results(args.run)
    near = [float(np.min(np.linalg.norm(np.asarray(r["path"])[:, :2] - np.asarray(r["goal"])[:2], axis=1)))
            <= args.radius for r in records]
    print(f"{args.run} ({attrs.get('task', 'pointgoal')}): {sum(near)} of {len(records)} paths pass within "
          f"{args.radius:g} m of their episode's goal ({100 * sum(near) / len(records):.1f}%)")


if __name__ == "__main__":
    main()
