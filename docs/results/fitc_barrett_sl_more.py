"""FITC's failure on SL Barrett DoFs 2 and 4, continued (fitc_barrett_sl_check.py showed the
hyperparameters): is the train NMSE above the test NMSE FITC's, or the data's (DTC+ME, the
Fig. 3(c) configuration, as a control)? And do more steps or more pseudo-inputs help?
Run from the repository root: python docs/results/fitc_barrett_sl_more.py"""
import time

from greedygp.datasets import load_barrett, nmse
from greedygp.estimator import FITCRegressor, SparseGPRegressor

ds = load_barrett("sl")
runs = {
    "dtc-me m=1000 (Fig. 3(c) row)": lambda: SparseGPRegressor(
        n_active=1000, batch_size=32, optimize_max_samples=5000, random_state=0),
    "fitc m=300, 300 steps (Fig. 3(c) row)": lambda: FITCRegressor(
        n_active=300, n_steps=300, optimize_max_samples=4000, random_state=0),
    "fitc m=300, 650 steps": lambda: FITCRegressor(
        n_active=300, n_steps=650, optimize_max_samples=4000, random_state=0),
    "fitc m=600, 300 steps": lambda: FITCRegressor(
        n_active=600, n_steps=300, optimize_max_samples=4000, random_state=0),
    "fitc m=300, 300 steps, fixed pseudo-inputs": lambda: FITCRegressor(
        n_active=300, n_steps=300, optimize_max_samples=4000, optimize_inducing=False,
        random_state=0),
}
for dof in (1, 3):
    for name, make in runs.items():
        est = make()
        t = time.perf_counter()
        est.fit(ds.X_train, ds.Y_train[:, dof])
        t = time.perf_counter() - t
        test = nmse(ds.Y_test[:, dof], est.predict(ds.X_test))
        train = nmse(ds.Y_train[:, dof], est.predict(ds.X_train))
        hyp = est.hyperparameters_[0] if isinstance(est.hyperparameters_, list) \
            else est.hyperparameters_
        print(f"DoF {dof + 1} {name:44s} test NMSE {100 * test:8.4f} %  train NMSE "
              f"{100 * train:8.4f} %  sf2 {hyp['signal_var']:.4g}  sn2 {hyp['noise_var']:.3g}"
              f"  {t:5.0f} s", flush=True)
