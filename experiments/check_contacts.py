"""Cross-check a result's recorded contact count against brute force on its final state.

Counts overlapping pairs of /final/position in the periodic /final/cell with an O(N²)
numpy minimum-image search and compares with the last /history/contacts row (the
engine's neighbor-list count, recorded at the same state).

    .venv/bin/python experiments/check_contacts.py experiments/results/*.h5
"""
import sys

import numpy as np

from jaxdem.io import read_result


def brute_force_contacts(position, radius, cell_rows):
    box = np.asarray(cell_rows).T
    s = np.linalg.solve(box, position.T).T
    count = 0
    for i in range(len(radius) - 1):
        ds = s[i + 1:] - s[i]
        ds -= np.round(ds)
        d = np.linalg.norm(ds @ box.T, axis=1)
        count += int(np.sum(d < radius[i] + radius[i + 1:]))
    return count


def main(paths):
    for p in paths:
        r = read_result(p)
        f = r["final"]
        n_bf = brute_force_contacts(f["position"], f["radius"], f["cell"])
        n_rec = int(r["history"]["contacts"][-1])
        print(f"{p}: recorded {n_rec} contacts, brute force {n_bf}: {'OK' if n_bf == n_rec else 'MISMATCH'}")


if __name__ == "__main__":
    main(sys.argv[1:])
