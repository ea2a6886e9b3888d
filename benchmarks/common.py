"""What the benchmark scripts share: the machine header of every results file, the GEMM
rate, best-of timing, measured runs in child processes, results files and markdown tables.

The scripts import it as a sibling module (``from common import ...``): Python puts a
script's own folder first on ``sys.path``, so ``python benchmarks/NAME.py`` from the
repository root finds it without any path manipulation. JAX is imported only by the
helpers that need it, so a script's child processes and its ``--help`` start quickly.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

__all__ = [
    "RESULTS_DIR",
    "Results",
    "best_of",
    "child_main",
    "cpu_model",
    "gemm_gflops",
    "gemm_program",
    "machine_info",
    "markdown_table",
    "ram_gib",
    "run_child",
]

#: Where results files go (``benchmarks/results``).
RESULTS_DIR = Path(__file__).resolve().parent / "results"


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``, else ``lscpu``, else ``platform.processor()``)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=5).stdout
        for line in out.splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return platform.processor() or platform.machine()


def ram_gib() -> float | None:
    """Total memory in GiB (``/proc/meminfo``), None where unknown."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 2**20, 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


def machine_info() -> dict[str, Any]:
    """The header of every results file: date (UTC), CPU model, cores, RAM, OS, Python,
    JAX (version and backend) and NumPy versions, and the 1-minute load average."""
    import jax
    import numpy as np

    return {"date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "cpu": cpu_model(), "cpu_count": os.cpu_count(),
            "ram_gib": ram_gib(), "platform": platform.platform(), "python": platform.python_version(), "jax": jax.__version__,
            "jax_backend": jax.default_backend(), "numpy": np.__version__, "loadavg_start": os.getloadavg()[0]}


def best_of(fn: Callable[..., Any], *args: Any, reps: int = 5) -> float:
    """Fastest of ``reps`` timed calls of ``fn(*args)`` in seconds, after one untimed call
    (compilation); every call is waited for with ``jax.block_until_ready``."""
    import jax

    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return min(times)


def gemm_program(precision: str = "float32", n: int = 2048) -> tuple[Callable[[Any], Any], Any]:
    """A jitted ``n × n`` matrix product and its input: float32, or bfloat16 inputs with
    float32 accumulation (``precision="bfloat16"``). ``2 n³`` FLOPs per call."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n), dtype=np.float32))
    if precision == "float32":
        return jax.jit(lambda x: x @ x), a
    if precision == "bfloat16":
        return jax.jit(lambda x: jnp.dot(x, x, preferred_element_type=jnp.float32)), a.astype(jnp.bfloat16)
    raise ValueError(f"precision must be float32 or bfloat16, got {precision!r}")


def gemm_gflops(precision: str = "float32", n: int = 2048, reps: int = 5) -> float:
    """This machine's ``n³`` matrix-product rate in GFLOP/s (best of ``reps``), the
    yardstick the kernel benchmarks divide by."""
    fn, a = gemm_program(precision, n)
    return 2 * n**3 / best_of(fn, a, reps=reps) / 1e9


def run_child(script: str | os.PathLike[str], kind: str, args: dict[str, Any], env: dict[str, str] | None = None) -> dict[str, Any]:
    """Run ``python SCRIPT --child KIND JSON`` (one measured run in a fresh process, so
    peak memory and compile caches are its own) and return the JSON it printed last.

    Raises:
        RuntimeError: the child failed (the end of its stderr in the message).
    """
    out = subprocess.run([sys.executable, str(script), "--child", kind, json.dumps(args)], capture_output=True, text=True,
                         env={**os.environ, **(env or {})})
    if out.returncode != 0:
        raise RuntimeError(f"{kind} child failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def child_main(child: Sequence[str] | None, handlers: dict[str, Callable[[dict[str, Any]], dict[str, Any]]]) -> bool:
    """The child side of :func:`run_child`: with ``child = (KIND, JSON)`` run
    ``handlers[KIND]`` on the parsed JSON, print its result as one JSON line and return
    True; return False when this process is not a child."""
    if not child:
        return False
    kind, payload = child
    print(json.dumps(handlers[kind](json.loads(payload))))
    return True


class Results:
    """A results file ``benchmarks/results/NAME-<YYYYmmdd-HHMM>[-quick].json`` (or ``path``)
    whose first key is :func:`machine_info`. Fill :attr:`data`; :meth:`save` rewrites the
    file atomically (call it after every part, so a killed benchmark keeps what it
    measured) and records the load average at that moment. With ``resume``, a ``path`` that
    exists is continued: its parts are loaded (the machine block is this machine's)."""

    def __init__(self, name: str, *, quick: bool = False, path: str | os.PathLike[str] | None = None,
                 resume: bool = False):
        stamp = time.strftime("%Y%m%d-%H%M")
        self.path = Path(path) if path is not None else RESULTS_DIR / f"{name}-{stamp}{'-quick' if quick else ''}.json"
        self.data: dict[str, Any] = {"machine": machine_info()}
        if resume and path is not None and self.path.is_file():
            self.data.update({k: v for k, v in json.loads(self.path.read_text()).items() if k != "machine"})

    def save(self) -> Path:
        self.data["machine"]["loadavg_end"] = os.getloadavg()[0]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.tmp")
        tmp.write_text(json.dumps(self.data, indent=1, default=_jsonable) + "\n")
        os.replace(tmp, self.path)
        return self.path


def _jsonable(x: Any) -> Any:
    """NumPy scalars and arrays as Python values (``json.dumps(default=...)``)."""
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def run_scores(run: Any) -> tuple[float, float]:
    """(final test log-lik, normalised AUC of the finite part of its test log-lik curve) of a
    :class:`prefekf.experiments.report.RunRecord`, as the report computes them."""
    import numpy as np

    from prefekf.maths.evaluation.stats import normalized_auc

    curve = run.curve("test_loglik")
    return run.final("test_loglik"), float(normalized_auc(curve[np.isfinite(curve)][None, :])[0])


def markdown_table(rows: Iterable[dict[str, Any]], columns: Sequence[tuple[str, str, str]], *, missing: str = "—") -> str:
    """A markdown table: one line per row, one column per ``(header, key, format)``
    (``format`` as in ``format(value, format)``; a missing or None value prints ``missing``)."""
    lines = ["| " + " | ".join(h for h, _, _ in columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        cells = [missing if r.get(k) is None else format(r[k], f) for _, k, f in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
