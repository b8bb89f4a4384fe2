"""Why FITC (m = 300, 300 steps on 4,000 rows, as in the Fig. 3(c) rows) fails on SL Barrett
DoFs 2 and 4: its learned hyperparameters (``hyperparameters_``: squared target units) and
its train NMSE.
Run from the repository root: python docs/results/fitc_barrett_sl_check.py"""
import time

from greedygp.datasets import load_barrett, nmse
from greedygp.estimator import FITCRegressor
ds = load_barrett("sl")
for dof in (1, 3, 0):
    est = FITCRegressor(n_active=300, n_steps=300, optimize_max_samples=4000, random_state=0)
    t = time.perf_counter(); est.fit(ds.X_train, ds.Y_train[:, dof]); t = time.perf_counter() - t
    test = nmse(ds.Y_test[:, dof], est.predict(ds.X_test))
    train = nmse(ds.Y_train[:, dof], est.predict(ds.X_train))
    print(f"DoF {dof + 1}: test NMSE {test:.4g}, train NMSE {train:.4g}, {t:.0f} s")
    print("   hyperparameters_", est.hyperparameters_, "n_iter_", est.n_iter_)
