"""Can fp32 runs be bit-identical across x86-64 CPUs? Digests of what decides a run's bits,
under this CPU's default kernels and under settings that pin the kernels to a common
instruction set, with the time each took, side by side in one run.

Each setting runs in a fresh process (the variables are read when the libraries load):

- ``default``: as tdterm runs;
- ``avx2``: every library asked for its AVX2 path (``ATEN_CPU_CAPABILITY=avx2``,
  ``MKL_CBWR=AVX2``, ``ONEDNN_MAX_CPU_ISA=AVX2``, ``OPENBLAS_CORETYPE=Haswell``): on an AVX2-only
  CPU what it runs anyway, on an AVX-512/AMX one the same instructions -- if the libraries
  keep their word;
- ``portable``: ``ATEN_CPU_CAPABILITY=default`` (torch's ATen kernels without AVX2/AVX-512),
  ``MKL_CBWR=COMPATIBLE`` (MKL's conditional numerical reproducibility: the same code path on
  every CPU), ``ONEDNN_MAX_CPU_ISA=AVX2`` (oneDNN no higher than AVX2) and
  ``OPENBLAS_CORETYPE=Haswell`` (NumPy's OpenBLAS kernel, AVX2).

What is digested (SHA-256 of the bytes, first 12 hex digits):

- ``mujoco``, ``bullet``, ``dmc``: 300 steps of a fixed action sequence in pendulum-mujoco,
  pendulum-bullet and walker-walk (the observations and rewards);
- ``matmul``: torch fp32 products of fixed 256x256 and 256x17 matrices, and NumPy's;
- ``ppo``: a PPO run of pendulum-mujoco (4096 env steps: two updates; learning curve and
  test returns); ``sac``: a SAC fp32 run (400 env steps, updates from step 100).

Two CPUs give the same bits under a setting where every digest of that setting is equal:
run this script on each and compare the printed lines. Equal digests on both CPUs under
``portable`` but not under ``default`` would make a ``--portable`` mode worth offering.

Usage: python benchmarks/portable.py [--settings default,avx2,portable]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SETTINGS = {
    "default": {},
    # Every library on its AVX2 path: what an AVX2-only CPU runs by default, asked of an
    # AVX-512/AMX one (MKL's AVX2 code path, torch's AVX2 kernels).
    "avx2": {
        "ATEN_CPU_CAPABILITY": "avx2",
        "MKL_CBWR": "AVX2",
        "ONEDNN_MAX_CPU_ISA": "AVX2",
        "OPENBLAS_CORETYPE": "Haswell",
    },
    "portable": {
        "ATEN_CPU_CAPABILITY": "default",
        "MKL_CBWR": "COMPATIBLE",
        "ONEDNN_MAX_CPU_ISA": "AVX2",
        "OPENBLAS_CORETYPE": "Haswell",
    },
}


def _digest(*arrays) -> str:
    import numpy as np

    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes())
    return h.hexdigest()[:12]


def child() -> dict:
    import numpy as np
    import torch

    torch.set_num_threads(1)
    from tdterm.core.machine import numerics
    from tdterm.core.runs import RunConfig
    from tdterm.train.tasks import make_env
    from tdterm.train.training import train

    out, seconds = {"numerics": numerics()}, {}
    rng = np.random.default_rng(0)
    for label, task, sign in (("mujoco", "pendulum-mujoco", "positive"), ("bullet", "pendulum-bullet", "positive"),
                              ("dmc", "walker-walk", "original")):  # fmt: skip
        start = time.perf_counter()
        env = make_env(task, sign)
        obs, _ = env.reset(seed=0)
        seen = [obs]
        actions = rng.uniform(-1, 1, size=(300, env.action_space.shape[0])).astype(np.float32)
        for a in actions:
            obs, r, terminated, truncated, _ = env.step(a)
            seen += [obs, [r]]
            if terminated or truncated:
                obs, _ = env.reset(seed=1)
                seen.append(obs)
        env.close()
        out[label] = _digest(*seen)
        seconds[label] = time.perf_counter() - start
    g = torch.Generator().manual_seed(0)
    a, b, c = torch.randn(256, 256, generator=g), torch.randn(256, 256, generator=g), torch.randn(256, 17, generator=g)
    x = np.random.default_rng(1).standard_normal((256, 64)).astype(np.float32)
    w = np.random.default_rng(2).standard_normal((64, 64)).astype(np.float32)
    out["matmul"] = _digest((a @ b).numpy(), (torch.tanh(a @ c)).numpy(), x @ w, np.tanh(x @ w))
    for label, config in (
        ("ppo", RunConfig("ppo", "underest", "pendulum-mujoco", "negative", 0, 10**9, 4096, 3)),
        ("sac", RunConfig("sac", "underest", "pendulum-mujoco", "negative", 0, 10**9, 400, 2,
                          overrides={"learning_starts": 100, "precision": "fp32"})),
    ):  # fmt: skip
        start = time.perf_counter()
        r = train(config, diagnostics=False)
        out[label] = _digest(r.learning_curve, r.test_returns)
        seconds[label] = time.perf_counter() - start
    out["seconds"] = seconds
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--child", help="(internal) write this process's digests to this file")
    parser.add_argument("--settings", default=",".join(SETTINGS))
    args = parser.parse_args()
    if args.child:
        Path(args.child).write_text(json.dumps(child()))  # a file: pybullet writes to stdout
        return 0
    from tdterm.core.machine import cpu_model

    print(f"CPU: {cpu_model()}")
    rows = {}
    for name in args.settings.split(","):
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore", **SETTINGS[name]}
        with tempfile.TemporaryDirectory() as folder:
            out = Path(folder) / "digests.json"
            proc = subprocess.run([sys.executable, __file__, "--child", str(out)], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
            if proc.returncode != 0 or not out.exists():
                print(f"{name} failed:\n{proc.stderr[-2000:]}")
                return 1
            rows[name] = json.loads(out.read_text())
    keys = ("mujoco", "bullet", "dmc", "matmul", "ppo", "sac")
    print(f"{'setting':9s} " + " ".join(f"{k:12s}" for k in keys) + "  torch kernels / NumPy BLAS")
    for name, r in rows.items():
        n = r["numerics"]
        print(
            f"{name:9s} " + " ".join(f"{r[k]:12s}" for k in keys) + f"  {n['torch_cpu_capability']} / {n['numpy_blas']}"
        )
    if len(rows) > 1:
        base = rows[next(iter(rows))]
        for name, r in list(rows.items())[1:]:
            same = [k for k in keys if r[k] == base[k]]
            ratios = ", ".join(f"{k} {r['seconds'][k] / base['seconds'][k]:.2f}x" for k in ("ppo", "sac"))
            print(f"{name} against {next(iter(rows))}: equal digests {', '.join(same) or 'none'}; time {ratios}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
