"""Where FITC's training error sits (SL Barrett DoF 4, the Fig. 3(c) configuration): its
training rows by FITC's input-dependent noise Lambda_ii = sf2 - Q_ii + sn2 (Q = K_nu K_uu^-1
K_un, standardised units), and the squared residual of each decile of Lambda.
Run from the repository root: python docs/results/fitc_barrett_sl_lambda.py"""
import numpy as np
from scipy.linalg import solve_triangular

from greedygp.datasets import load_barrett
from greedygp.estimator import FITCRegressor

ds = load_barrett("sl")
dof = 3
y = ds.Y_train[:, dof]
est = FITCRegressor(n_active=300, n_steps=300, optimize_max_samples=4000, random_state=0)
est.fit(ds.X_train, y)
p = est.predictors_[0]
h = p.hyperparameters
ell, sf2, sn2 = np.exp(h.log_lengthscale), np.exp(h.log_signal_var), np.exp(h.log_noise_var)
Z = (ds.X_train - est.x_mean_) / est.x_scale_ / ell
U = p.active_inputs / ell
K_nu = sf2 * np.exp(-0.5 * ((Z[:, None, :] - U[None, :, :]) ** 2).sum(-1))
V = solve_triangular(p.chol_active, K_nu.T, lower=True)  # L^-1 K_un, chol_active = chol(K_uu)
lam = sf2 - (V * V).sum(0) + sn2
resid2 = ((y - est.predict(ds.X_train)) / p.y_scale) ** 2  # standardised units
order = np.argsort(lam)
print(f"sf2 {sf2:.4g}, sn2 {sn2:.3g}; Lambda: median {np.median(lam):.3g}, max {lam.max():.3g}")
print("decile of Lambda | mean Lambda | mean squared residual | share of the training SSE")
for k, rows in enumerate(np.array_split(order, 10)):
    print(f"{k + 1:2d} | {lam[rows].mean():.3g} | {resid2[rows].mean():.3g} | "
          f"{resid2[rows].sum() / resid2.sum():.3f}")
print(f"Spearman rank correlation of Lambda and the squared residual: "
      f"{np.corrcoef(np.argsort(order), np.argsort(np.argsort(resid2)))[0, 1]:.3f}")
