"""Accuracy of the C library's variance layouts against the Python library on a saved model.

Loads MODEL (a file written by ``save()``) into the C predictor with the default
8-byte factor and with ``GGRT_LOAD_COMPACT_VARIANCE`` (6 bytes per entry), predicts
the latent and noisy variances of the SARCOS test inputs (or of random inputs around
the model's training scale with ``--random N``), and prints, per output, the largest
and median relative error of each against ``greedygp.load(MODEL).predict(X,
return_std=True)``, together with the smallest latent variance relative to the prior
(where the cancellation ``sf2 - ||T k||^2`` is worst). The issue-11 target is 1e-5.

    python benchmarks/compact_variance_accuracy.py MODEL.ggp [--n-test 500]
    python benchmarks/compact_variance_accuracy.py MODEL.ggp --random 500

A SARCOS model to check (about 30 min on a busy 2-core machine)::

    python - <<'EOF'
    import numpy as np, greedygp
    from greedygp.datasets import load_sarcos
    ds = load_sarcos("real")
    idx = np.random.default_rng(0).choice(len(ds.X_train), 6000, replace=False)
    greedygp.SparseGPRegressor(n_active=1000, n_em_iter=3, optimize_max_samples=3000,
                               batch_size=32, random_state=0).fit(
        ds.X_train[idx], ds.Y_train[idx]).save("sarcos_m1000.ggp")
    EOF
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model")
    parser.add_argument("--n-test", type=int, default=500, help="SARCOS test rows to use")
    parser.add_argument("--random", type=int, default=0,
                        help="use this many random inputs (x_mean + x_scale * N(0, 1))")
    args = parser.parse_args(argv)

    import greedygp
    from greedygp.model_file import read_model
    from greedygp.realtime import RealtimePredictor

    contents = read_model(args.model)
    if args.random:
        rng = np.random.default_rng(0)
        X = contents.x_mean + contents.x_scale * rng.normal(size=(args.random,
                                                                  contents.n_features))
        source = f"{args.random} random inputs"
    else:
        from greedygp.datasets import load_sarcos

        X = load_sarcos("real").X_test[: args.n_test]
        source = f"the first {len(X)} SARCOS (real) test inputs"
    est = greedygp.load(args.model)
    _, std = est.predict(X, return_std=True)
    _, noisy_std = est.predict(X, return_std=True, include_noise=True)
    ref_latent = np.asarray(std).reshape(len(X), -1) ** 2
    ref_noisy = np.asarray(noisy_std).reshape(len(X), -1) ** 2
    print(f"model {args.model}: {len(contents.outputs)} outputs, m = "
          f"{[o.n_active for o in contents.outputs]}, d = {contents.n_features}; {source}")
    results = {}
    for mode in ("factor", "compact"):
        with RealtimePredictor.load(args.model, compact_variance=mode == "compact") as rt:
            _, latent, noisy = rt.predict_batch(X, variance=True)
        results[mode] = (np.abs(latent - ref_latent) / ref_latent,
                         np.abs(noisy - ref_noisy) / ref_noisy)
    print(f"{'output':>6} {'min latent/prior':>17} | {'factor latent max':>17} "
          f"{'compact latent max':>18} {'median':>9} {'compact noisy max':>17}")
    for j, out in enumerate(contents.outputs):
        prior = out.y_scale**2 * np.exp(out.hyperparameters.log_signal_var)
        f_lat, _ = results["factor"]
        c_lat, c_noisy = results["compact"]
        print(f"{j:>6} {np.min(ref_latent[:, j]) / prior:>17.2e} | {f_lat[:, j].max():>17.2e} "
              f"{c_lat[:, j].max():>18.2e} {np.median(c_lat[:, j]):>9.1e} "
              f"{c_noisy[:, j].max():>17.2e}")
    c_lat, c_noisy = results["compact"]
    print(f"all outputs: compact latent max {c_lat.max():.2e}, noisy max {c_noisy.max():.2e} "
          "(target 1e-5)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
