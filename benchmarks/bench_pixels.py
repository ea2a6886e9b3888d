"""Reward learning from pixels (BENCHMARKS.md, "Pixels"): what the default pixel run costs
on this CPU, phase by phase, and how well the pixel methods learn.

Parts (``--part``, repeatable; results in ``benchmarks/results/pixels-<stamp>.json``,
rewritten after every run, so a killed benchmark keeps what it measured):

- ``time``: ``prefekf run --dataset TASK`` at its defaults in a child process, twice: cold
  (empty encoder and fine-tuning caches: pretraining included) and warm (the dataset and
  the pretrained encoder cached, the fine-tuning not), each split into render (the
  dataset's recorded first rendering), encoder pretraining, fine-tuning, embedding and the
  loop (compile + updates + scoring), with the child's peak RSS.
- ``quality``: B = 60, seeds ``--seeds``, on each task of ``--tasks``: active and random
  PreferenceEKF, active ensemble and dropout on frames, the state EKF on the same steps
  (``--model mlp``, the state twin), and active EKF with a randomly initialised encoder
  (``--pretrain-steps 0``) against the self-supervised one, the paper's mean-pooled
  embeddings (``--pooling mean``) against per-frame rewards, and θ* from the filter's own
  warm-up on the embeddings (``--head-fit warmup``, with SGD, Adam or the SVD subspace, the
  ``*-head-warmup*`` variants) or with a learnable scale (``-o scale_direction=true``: of
  the whole θ*, or with ``-o scale_layers=last`` of its output layer, the ``*-scale*``
  variants) against the paper's fine-tuned head. ``--dataset-seed 1`` runs them on the tuning data. Final test log-likelihood,
  accuracy, reward quality and time per run. The ``*-resnet18`` variants (``--encoder
  resnet18``: EKF active and random, ensemble, dropout) are for a GPU and run only when
  named: ``--part quality --variants ekf-active-resnet18 ekf-random-resnet18
  ensemble-active-resnet18 dropout-active-resnet18``.
- ``resnet18``: the cost of ``--encoder resnet18`` (84 px, 3 frames): embedding a batch
  and one fine-tuning step (16 pairs × 10 steps), timed, and the default run's time
  extrapolated from them (a full CPU run takes hours).

``python benchmarks/bench_pixels.py --part time --part quality --part resnet18`` (about
3 h on 2 quiet cores; each quality run 3–5 min). Runs are resumable: a results file given
with ``--results`` skips the runs it already holds.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common import Results, child_main, gemm_gflops, markdown_table, run_child

TASKS = ("halfcheetah-mixed-pixels", "walker2d-mixed-pixels")
#: the paper's rule, PreferenceEKF's default until 2026-12-25: the rows recorded before keep it
ARGMAX = {"selection": "argmax", "selection_power": 1.0}
VARIANTS: dict[str, dict[str, Any]] = {
    # PreferenceEKF's default since 2026-12-25: InfoGain queries drawn ∝ score² (--selection power)
    "ekf-active-power": {"method": "ekf", "acquisition": "infogain", "selection": "power", "selection_power": 2.0},
    "state-ekf-active-power": {"method": "ekf", "acquisition": "infogain", "model": "mlp", "selection": "power",
                               "selection_power": 2.0},
    "ekf-active": {"method": "ekf", "acquisition": "infogain", **ARGMAX},
    "ekf-random": {"method": "ekf", "acquisition": "random"},
    "ensemble-active": {"method": "ensemble", "acquisition": "infogain"},
    "dropout-active": {"method": "dropout", "acquisition": "infogain"},
    "state-ekf-active": {"method": "ekf", "acquisition": "infogain", **ARGMAX, "model": "mlp"},
    "ekf-active-random-encoder": {"method": "ekf", "acquisition": "infogain", **ARGMAX, "pretrain_steps": 0},
    "ekf-active-mean-pooling": {"method": "ekf", "acquisition": "infogain", **ARGMAX, "pooling": "mean"},
    # θ* from the filter's own warm-up SGD on the embedded warm-up pairs (--head-fit warmup) ...
    "ekf-active-head-warmup": {"method": "ekf", "acquisition": "infogain", **ARGMAX, "head_fit": "warmup"},
    "ekf-random-head-warmup": {"method": "ekf", "acquisition": "random", "head_fit": "warmup"},
    # ... with Adam, lr 1e-4, minibatches of 8 (how the baselines train their heads)
    "ekf-active-head-warmup-adam": {"method": "ekf", "acquisition": "infogain", **ARGMAX, "head_fit": "warmup",
                                    "method_options": {"sgd": {"optimizer": "adam", "learning_rate": 1e-4, "batch_size": 8}}},
    # ... in the state tasks' subspace: the SVD of its SGD iterates, d = 200
    "ekf-active-head-warmup-svd": {"method": "ekf", "acquisition": "infogain", **ARGMAX, "head_fit": "warmup",
                                   "method_options": {"subspace": "svd", "subspace_dim": 200}},
    # a prior five times wider (W = 0.35): a softer predictive around a single overconfident head
    "ekf-active-prior-wide": {"method": "ekf", "acquisition": "infogain", **ARGMAX, "method_options": {"prior_var": 0.35}},
    "ekf-random-prior-wide": {"method": "ekf", "acquisition": "random", "method_options": {"prior_var": 0.35}},
    # the fine-tuned head with its own scale as one subspace direction (a learnable temperature)
    "ekf-active-scale": {"method": "ekf", "acquisition": "infogain", **ARGMAX, "method_options": {"scale_direction": True}},
    # ... the output layer's scale only: exactly a temperature on the logits, linear in its coordinate
    "ekf-active-scale-last": {"method": "ekf", "acquisition": "infogain",
                              "method_options": {"scale_direction": True, "scale_layers": "last"}},
    "ekf-random-scale-last": {"method": "ekf", "acquisition": "random",
                              "method_options": {"scale_direction": True, "scale_layers": "last"}},
    # the annotation app's setting: no fine-tuning (the pretrained backbone frozen, θ* from the filter's warm-up)
    "ekf-active-frozen": {"method": "ekf", "acquisition": "infogain", "finetune_steps": 0,
                          "method_options": {"scale_direction": False}},
    "ekf-active-frozen-scale-last": {"method": "ekf", "acquisition": "infogain", "finetune_steps": 0,
                                     "method_options": {"scale_direction": True, "scale_layers": "last"}},
    # the paper's backbone: hours a run on 2 CPU cores, minutes on a GPU (not in the default set)
    "ekf-active-resnet18": {"method": "ekf", "acquisition": "infogain", "encoder": "resnet18"},
    "ekf-random-resnet18": {"method": "ekf", "acquisition": "random", "encoder": "resnet18"},
    "ensemble-active-resnet18": {"method": "ensemble", "acquisition": "infogain", "encoder": "resnet18"},
    "dropout-active-resnet18": {"method": "dropout", "acquisition": "infogain", "encoder": "resnet18"},
}
#: the pixel EKF variants recorded before θ*'s output-scale direction became an image-data
#: default (2026-12-25) keep running without it
for _name in ("ekf-active-power", "ekf-active", "ekf-random", "ekf-active-random-encoder", "ekf-active-mean-pooling",
              "ekf-active-head-warmup", "ekf-random-head-warmup", "ekf-active-head-warmup-adam", "ekf-active-head-warmup-svd",
              "ekf-active-prior-wide", "ekf-random-prior-wide"):
    VARIANTS[_name] = {**VARIANTS[_name], "method_options": {**VARIANTS[_name].get("method_options", {}), "scale_direction": False}}
#: the quality table's rows (the first two: PreferenceEKF's defaults on image data); the θ*
#: variants and ResNet18 run when named
DEFAULT_VARIANTS = ["ekf-active-scale-last", "ekf-random-scale-last", "ekf-active-power", "ekf-active", "ekf-random",
                    "ensemble-active", "dropout-active", "state-ekf-active", "state-ekf-active-power", "ekf-active-random-encoder",
                    "ekf-active-mean-pooling"]


def _one_run(args: dict[str, Any]) -> dict[str, Any]:
    """Child: one run; its timings, metrics and peak memory."""
    from prefekf.experiments.runner import run
    from prefekf.learning.config import RunConfig

    t0 = time.perf_counter()
    res = run(RunConfig(**args["settings"]), args.get("out"), overwrite=True)
    total = time.perf_counter() - t0
    tim = res.summary["timing"]
    image = (res.image or {}) if hasattr(res, "image") else {}
    itim = image.get("timing") or {}
    loop = sum(tim["compile_s"].values()) + tim["total_update_s"] + tim["total_acquire_s"] + tim["total_eval_s"] + tim["init_s"]
    return {"total_s": total, "load_data_s": tim["load_data_s"], "prepare_task_s": tim["prepare_task_s"],
            "render_first_s": res.task.dataset.metadata.get("render_seconds"), "pretrain_s": image.get("pretrain_s"),
            "encoder_cached": image.get("cached"), "finetune_s": itim.get("finetune_s"), "embed_s": itim.get("embed_s"),
            "loop_s": loop, "reward_quality_s": tim.get("reward_quality_s"),
            "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, **res.summary["final"],
            "warmup_loglik": res.summary["warmup_metrics"]["test_loglik"], **res.summary["reward_quality"],
            "flip_rate": res.summary["task"]["label_flip_rate_test"]}


def _resnet_cost(args: dict[str, Any]) -> dict[str, Any]:
    """Child: ResNet18's embedding and fine-tuning step times (module docstring)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from common import best_of
    from prefekf.maths.image_model import FramePairs, ImageRewardModel
    from prefekf.maths.resnet18 import ResNet18
    from prefekf.maths.reward_model import RewardMLP

    net = ResNet18(frame_stack=3, image_size=84)
    model = ImageRewardModel(net, RewardMLP(obs_dim=512, hidden=(256, 256)))
    p = {"encoder": jax.jit(net.init)(jax.random.key(0)), "head": model.head.init(jax.random.key(1))}
    frames = jnp.asarray(np.random.default_rng(0).integers(0, 256, (400, 84, 84, 3), dtype=np.uint8))
    idx = jnp.asarray(np.stack([np.arange(64), np.arange(64) + 1, np.arange(64) + 2], 1).astype(np.int32))
    embed_s = best_of(jax.jit(model.embed), p["encoder"], frames, idx, reps=2) / 64
    seg = jnp.asarray(np.arange(16 * 10 * 3).reshape(16, 10, 3) % 400, jnp.int32)
    pairs = FramePairs(seg, jnp.ones((16, 10)), seg[::-1], jnp.ones((16, 10)), jnp.ones(16), jnp.ones(16))
    grad = jax.jit(jax.grad(lambda q: model.bt_loss(q, frames, pairs, 0.1)))
    step_s = best_of(grad, p, reps=1)
    return {"flops_per_frame": net.flops(), "embed_s_per_frame": embed_s, "finetune_step_s": step_s,
            "default_run_estimate_s": 300 * step_s + 10_000 * embed_s}


def _quality_rows(res: Results, tasks: list[str], seeds: list[int], budget: int, variants: list[str], dataset_seed: int = 0) -> None:
    rows = res.data.setdefault("quality", {})
    for seed in seeds:  # one whole seed first, so a cut-short benchmark still compares every variant
        for task in tasks:
            label = task if dataset_seed == 0 else f"{task}@{dataset_seed}"  # @1: the tuning data
            for name in variants:
                variant = VARIANTS[name]
                key = f"{label}/{name}/seed{seed}"
                if key in rows:
                    continue
                # the rows were measured with the paper's option defaults: frames keep them (an image default),
                # the state twin (--model mlp) would otherwise re-fit every 20 labels since 2026-12-25
                settings = {"dataset": task, "dataset_seed": dataset_seed, "budget": budget, "seed": seed, "compile_cache": True,
                            "option_defaults": "paper", **variant}
                rows[key] = {"task": label, "variant": name, "seed": seed, **run_child(__file__, "run", {"settings": settings})}
                res.save()
                print(key, {k: rows[key][k] for k in ("test_loglik", "total_s")}, flush=True)


def _time_rows(res: Results, task: str) -> None:
    cache = Path(os.environ.get("PREFEKF_CACHE_DIR") or Path.home() / ".cache" / "prefekf")
    for label in ("cold", "warm"):
        if label in res.data.get("time", {}):
            continue
        if label == "cold":
            shutil.rmtree(cache / "encoders", ignore_errors=True)
        shutil.rmtree(cache / "finetuned", ignore_errors=True)  # fine-tuning is part of every run
        with tempfile.TemporaryDirectory() as d:
            out = run_child(__file__, "run", {"settings": {"dataset": task}, "out": str(Path(d) / "run")})
        res.data.setdefault("time", {})[label] = out
        res.save()
        print(label, out, flush=True)


def _summary(data: dict[str, Any]) -> str:
    import numpy as np

    by: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in data.get("quality", {}).values():
        by.setdefault((r["task"], r["variant"]), []).append(r)
    rows = []
    for (task, variant), rs in sorted(by.items()):
        ll = np.array([r["test_loglik"] for r in rs])
        rows.append({"task": task, "variant": variant, "n": len(rs), "ll": ll.mean(), "se": ll.std(ddof=1) / np.sqrt(len(ll)) if len(ll) > 1
                     else None, "acc": np.mean([r["test_acc"] for r in rs]),
                     "corr": np.mean([r["segment_return_pearson"] or np.nan for r in rs]),
                     "min": np.mean([r["total_s"] for r in rs]) / 60})
    return markdown_table(rows, [("task", "task", "s"), ("variant", "variant", "s"), ("seeds", "n", "d"),
                                 ("test log-lik", "ll", ".3f"), ("± s.e.", "se", ".3f"), ("accuracy", "acc", ".3f"),
                                 ("return corr.", "corr", ".2f"), ("min/run", "min", ".1f")])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--child", nargs=2, metavar=("KIND", "JSON"))
    ap.add_argument("--part", action="append", choices=("time", "quality", "resnet18"), default=[])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--budget", type=int, default=60)
    ap.add_argument("--dataset-seed", type=int, default=0, help="The built-in tasks' dataset seed (1: the tuning data).")
    ap.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=DEFAULT_VARIANTS,
                    help="The quality part's variants (default: the quality table's; the θ* and *-resnet18 variants when named).")
    ap.add_argument("--results", type=Path, help="Continue this results file.")
    ap.add_argument("--summary", type=Path, help="Print the quality table of a results file and exit.")
    a = ap.parse_args()
    if child_main(a.child, {"run": _one_run, "resnet18": _resnet_cost}):
        return
    if a.summary is not None:
        print(_summary(json.loads(a.summary.read_text())))
        return
    res = Results("pixels", path=a.results, resume=True)
    res.data.setdefault("gemm_gflops", gemm_gflops())
    for part in a.part:
        if part == "time":
            _time_rows(res, a.tasks[0])
        elif part == "quality":
            _quality_rows(res, a.tasks, a.seeds, a.budget, a.variants, a.dataset_seed)
        elif "resnet18" not in res.data:
            res.data["resnet18"] = run_child(__file__, "resnet18", {})
        res.save()
    print(f"results: {res.path}")
    if res.data.get("quality"):
        print(_summary(res.data))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
