"""How close the test rows of each Fig. 3 data set lie to training rows: the NMSE of a
1-nearest-neighbour predictor (inputs standardised by the training columns), per DoF.

A split whose test rows sit between training rows of the same trajectories rewards
interpolation; this prints how much. Run from the repository root:

    python docs/results/nearest_neighbour_check.py > docs/results/nearest-neighbour.csv
"""
import numpy as np

from greedygp.datasets import load_barrett, load_sarcos, nmse


def nearest_rows(X_train: np.ndarray, X_test: np.ndarray, block: int = 1000) -> np.ndarray:
    """Index of the nearest training row for every test row, in standardised units."""
    mu, sd = X_train.mean(0), X_train.std(0)
    sd[sd == 0] = 1.0
    Z, Zt = (X_train - mu) / sd, (X_test - mu) / sd
    z2 = (Z**2).sum(1)
    out = np.empty(len(Zt), dtype=int)
    for s in range(0, len(Zt), block):
        q = Zt[s:s + block]
        out[s:s + block] = ((q**2).sum(1)[:, None] + z2[None, :] - 2 * q @ Z.T).argmin(1)
    return out


print("dataset,dof,nmse_1nn")
for name, ds in [("sarcos-real", load_sarcos("real")), ("sarcos-sl", load_sarcos("sl")),
                 ("barrett-real", load_barrett("real")), ("barrett-sl", load_barrett("sl"))]:
    nn = nearest_rows(ds.X_train, ds.X_test)
    for j, value in enumerate(nmse(ds.Y_test, ds.Y_train[nn])):
        print(f"{name},{j},{value:.6g}")
