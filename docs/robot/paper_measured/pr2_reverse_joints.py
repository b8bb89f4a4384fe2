"""Fit the PR2 joints in reverse order into the same checkpoint folder as the running
`examples.pr2.run` (which fits 0..6 and loads any joint whose checkpoint exists when it
reaches it), so the two cores share the 7 joints. Same data, same options, same seeds:
the per-joint models are those the main run would fit itself."""
import sys
from pathlib import Path

import numpy as np

from examples.pr2.arm import ARM_JOINTS
from examples.pr2.collect import Dataset
from examples.pr2 import learn

out = Path("/work/main/results/pr2-paper-measured")
stop_at = int(sys.argv[1]) if len(sys.argv) > 1 else 3   # fit joints 6..stop_at
train = Dataset.load(out / "data_train.npz")
X, tau = learn._checked_inputs(train.inputs("measured"), train.targets("measured"))
tau, y_scale, noise_var = learn._output_scale(tau, None)
folder = out / "joints"
from tqdm import tqdm
for j in range(6, stop_at - 1, -1):
    joint = ARM_JOINTS[j]
    path = folder / f"{joint}.ggp"
    params = dict(n_active=1000, criterion="me", batch_size=32, n_em_iter=10,
                  optimize_max_samples=50000, random_state=0 + j, noise_var=noise_var)
    if learn._load_checkpoint(path, params, X.shape[0], None, None) is not None:
        print(joint, "already there", flush=True)
        continue
    bar = tqdm(total=11, disable=True)
    model = learn._fit_joint(X, tau[:, j], params, joint, bar, 11, lengthscale=None,
                             blas_threads=1, prior_mean=None)
    if path.exists():
        print(joint, "was written meanwhile; keeping that one", flush=True)
        continue
    model.save(path)
    print(joint, "fitted", model.fit_time_, flush=True)
