"""The machine a job runs on: CPU model and flags, CUDA facts, and whether bf16 pays off here.

`cpu_model()` / `cpu_flags()` read /proc/cpuinfo (the platform module elsewhere). `cuda_facts()`
says what torch was built for, which driver is installed (from /proc/driver/nvidia/version or
`nvidia-smi`, when readable) and what torch sees; `cuda_missing_reason()` turns that into one
line. `cpu_bf16_faster()` decides `precision: auto` on a CPU: AMX-BF16 yes; no bf16 instructions at
all (neither AMX-BF16 nor AVX512-BF16) no; AVX512-BF16 without AMX by a short measured matmul
probe. oneDNN's ISA cap (`ONEDNN_MAX_CPU_ISA`, or the older `DNNL_MAX_CPU_ISA`) hides instructions
the flags still list (`AVX512_CORE` runs bf16 matmuls emulated, about 30x slower than with AMX), so
under a cap the probe decides. The verdict is cached per host, CPU, torch and cap in
`~/.cache/asyncwm/` ($XDG_CACHE_HOME honoured), so every job of one host decides alike.
`python -m jobs.hardware [--require-cuda] [--expect-cuda 12.8]` prints the facts and exits 1 when
CUDA is required but unusable or torch is another build (the image's checks).
"""

from __future__ import annotations

import json
import os
import platform
import re
import socket
import subprocess
import sys
import time
from functools import cache
from pathlib import Path

import torch

from jobs.atomic import atomic_write_json

BF16_FLAGS = ("amx_bf16", "avx512_bf16")       # the CPU flags that carry bf16 matmul instructions
PROBE_SHAPE = (4096, 128, 512)                   # (rows, in, out): a paper-model MLP matmul, batch 128 x 32
PROBE_VERSION = 1                                # bump when the probe or its rule changes


def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return ""


@cache
def cpu_model() -> str:
    """The CPU's marketing name ("Intel(R) Xeon(R) ...")."""
    match = re.search(r"^model name\s*:\s*(.+)$", _cpuinfo(), re.M)
    return match.group(1).strip() if match else (platform.processor() or platform.machine() or "unknown CPU")


@cache
def cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (empty where /proc/cpuinfo is unreadable)."""
    match = re.search(r"^(?:flags|Features)\s*:\s*(.+)$", _cpuinfo(), re.M)
    return frozenset(match.group(1).split()) if match else frozenset()


def isa_cap() -> str | None:
    """oneDNN's ISA cap as set in the environment (upper case), or None where none is set.

    oneDNN reads `ONEDNN_MAX_CPU_ISA` first, then `DNNL_MAX_CPU_ISA`; `DEFAULT` and `ALL` mean no cap.
    """
    for name in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA"):
        value = os.environ.get(name, "").strip().upper()
        if value:
            return None if value in ("DEFAULT", "ALL") else value
    return None


def matmul_flags(flags: frozenset[str] | None = None) -> list[str]:
    """The flags that matter for matmul speed (AVX2/FMA, AVX-512, bf16, AMX), sorted."""
    flags = cpu_flags() if flags is None else flags
    return sorted(f for f in flags if f in ("avx2", "fma") or f.startswith(("avx512", "amx")))


def cpu_summary() -> str:
    """One line for benchmarks and logs: model, core count, matmul flags."""
    cap = isa_cap()
    return (f"{cpu_model()} ({os.cpu_count()} cores; flags: {' '.join(matmul_flags()) or 'none of avx2/avx512/amx'}"
            + (f"; oneDNN ISA capped at {cap}" if cap else "") + ")")


# ---- CUDA -------------------------------------------------------------------------------------

def driver_version() -> str | None:
    """The NVIDIA driver's version, or None where no driver is readable."""
    try:
        match = re.search(r"Kernel Module(?: for \S+)?\s+(\d+(?:\.\d+)+)",
                          Path("/proc/driver/nvidia/version").read_text())
        if match:
            return match.group(1)
    except OSError:
        pass
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=10)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip().splitlines()[0].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return None


def cuda_facts() -> dict:
    """What torch was built for, the driver, and what torch sees (touches CUDA: GPU jobs only)."""
    available = torch.cuda.is_available()
    facts = {"torch": torch.__version__, "torch_cuda": torch.version.cuda, "driver": driver_version(),
             "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"), "available": available,
             "device_count": torch.cuda.device_count() if available else 0, "gpus": []}
    if available:
        facts["gpus"] = [torch.cuda.get_device_name(i) for i in range(facts["device_count"])]
        facts["bf16"] = bool(torch.cuda.is_bf16_supported(including_emulation=False))   # native, not emulated
    return facts


def cuda_missing_reason(facts: dict | None = None) -> str:
    """Why CUDA is unusable here, in one line (torch's build, the driver, what torch sees)."""
    f = cuda_facts() if facts is None else facts
    build = f"torch {f['torch']} is a CPU-only build" if not f["torch_cuda"] else \
        f"torch {f['torch']} is built for CUDA {f['torch_cuda']}"
    driver = f"NVIDIA driver {f['driver']}" if f["driver"] else "no NVIDIA driver readable (no /proc/driver/nvidia, " \
        "no nvidia-smi)"
    return (f"{build}; {driver}; torch.cuda.is_available() is {f['available']} with "
            f"CUDA_VISIBLE_DEVICES={f['cuda_visible_devices']!r}"
            + ("; the driver may be older than this CUDA build needs" if f["torch_cuda"] and f["driver"] else ""))


def gpu_summary(device: str | torch.device = "cuda") -> str:
    """The GPU's model, torch's CUDA version and the driver, in one line (CUDA devices only)."""
    index = torch.device(device).index or 0
    return f"{torch.cuda.get_device_name(index)}, CUDA {torch.version.cuda}, driver {driver_version() or '?'}"


def hardware_label(device: str | torch.device) -> str:
    """The model a job computes on: the GPU (with CUDA and driver) for CUDA, else the CPU."""
    if torch.device(device).type == "cuda":
        return gpu_summary(device)
    cap = isa_cap()
    return f"{cpu_model()} (oneDNN ISA capped at {cap})" if cap else cpu_model()


# ---- bf16 on a CPU ----------------------------------------------------------------------------

def cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "asyncwm"


def matmul_rates(seconds: float = 0.25) -> dict[str, float]:
    """Measured GFLOP/s of one PROBE_SHAPE matmul in fp32 and in bf16 on this CPU (current threads)."""
    rows, n_in, n_out = PROBE_SHAPE
    gen = torch.Generator().manual_seed(0)
    x, w = torch.randn(rows, n_in, generator=gen), torch.randn(n_in, n_out, generator=gen)
    rates = {}
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        a, b = x.to(dtype), w.to(dtype)
        torch.matmul(a, b)  # warm-up (kernel selection, JIT of oneDNN primitives)
        best, t_end = float("inf"), time.perf_counter() + seconds
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            for _ in range(4):
                torch.matmul(a, b)
            best = min(best, (time.perf_counter() - t0) / 4)
        rates[name] = 2.0 * rows * n_in * n_out / best / 1e9
    return rates


def matmul_ceiling(dtype: torch.dtype, device: str | torch.device = "cpu", n: int = 2048, reps: int = 10) -> float:
    """Best-of-`reps` GFLOP/s of one n x n matmul in `dtype` (current threads): the benchmarks' ceiling."""
    device = torch.device(device)
    a, b = torch.randn(n, n, device=device).to(dtype), torch.randn(n, n, device=device).to(dtype)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    for _ in range(2):
        a @ b
    sync()
    best = float("inf")
    for _ in range(reps):
        t = time.perf_counter()
        a @ b
        sync()
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best / 1e9


def bf16_rule(flags: frozenset[str], cap: str | None = None) -> bool | None:
    """The flags' verdict: True (AMX-BF16), False (no bf16 instructions), None (measure).

    Under a oneDNN ISA cap (`cap`), only the probe can say what the kernels oneDNN still may use do.
    """
    if not any(f in flags for f in BF16_FLAGS):
        return False
    if cap is not None:
        return None
    if "amx_bf16" in flags:
        return True
    return None


def cpu_bf16_decision() -> dict:
    """This host's bf16-vs-fp32 verdict and how it was reached (cached per host, CPU, torch and ISA cap)."""
    ident = {"host": socket.gethostname(), "cpu": cpu_model(), "torch": torch.__version__, "version": PROBE_VERSION,
             "isa_cap": isa_cap()}
    name = ident["host"] + (f"-{ident['isa_cap']}" if ident["isa_cap"] else "")
    path = cache_dir() / f"precision-{re.sub(r'[^A-Za-z0-9_.-]', '_', name)}.json"
    try:
        cached = json.loads(path.read_text())
        if {k: cached.get(k) for k in ident} == ident and isinstance(cached.get("bf16_faster"), bool):
            return cached
    except (OSError, ValueError):
        pass
    verdict = bf16_rule(cpu_flags(), ident["isa_cap"])
    decision = {**ident, "bf16_faster": verdict, "by": "cpu flags"}
    if verdict is None:
        rates = matmul_rates()
        decision = {**ident, "bf16_faster": rates["bf16"] > rates["fp32"], "by": "measured matmul probe",
                    "gflops": {k: round(v, 1) for k, v in rates.items()}, "threads": torch.get_num_threads()}
    try:
        atomic_write_json(path, decision, indent=1)
    except OSError:
        pass   # an unwritable home: decide again next time
    return decision


def cpu_bf16_faster() -> bool:
    """Whether bf16 matmuls beat fp32 on this CPU (see `cpu_bf16_decision`)."""
    return bool(cpu_bf16_decision()["bf16_faster"])


def main(argv: list[str] | None = None) -> int:
    import argparse
    ap = argparse.ArgumentParser(description="print this machine's CPU and CUDA facts")
    ap.add_argument("--require-cuda", action="store_true", help="exit 1 unless torch can use a GPU here")
    ap.add_argument("--expect-cuda", default=None, metavar="X.Y", help="exit 1 unless torch is built for CUDA X.Y "
                    "('none': a CPU-only build)")
    args = ap.parse_args(argv)
    print(f"cpu: {cpu_summary()}")
    facts = cuda_facts()
    print(f"cuda: {json.dumps(facts)}")
    built = facts["torch_cuda"] or "none"
    if args.expect_cuda is not None and built != args.expect_cuda:
        print(f"asyncwm: torch {facts['torch']} is built for CUDA {built}, expected {args.expect_cuda}", file=sys.stderr)
        return 1
    if args.require_cuda and not facts["available"]:
        print(f"asyncwm: CUDA is required on this worker but unusable: {cuda_missing_reason(facts)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
