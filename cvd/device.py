"""Device and thread selection shared by the stages."""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import os
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import torch

from .errors import CvdError

DEVICES = ("auto", "cpu", "cuda")
PRECISIONS = ("auto", "fp32", "bf16")


def check_device_name(name: str) -> None:
    """Raise CvdError unless ``name`` is one of DEVICES."""
    if name not in DEVICES:
        raise CvdError(f"unknown device {name!r}", hint=f"choose one of {', '.join(DEVICES)}")


def cpu_threads(threads: int) -> int:
    """The CPU threads a stage uses: ``threads``, or one per core for 0."""
    return threads if threads > 0 else os.cpu_count() or 1


def limit_cpu_threads(threads: int) -> None:
    """Cap the thread pools of torch and OpenCV at ``threads``; 0 leaves them at one per core."""
    if threads > 0:
        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)


def select_device(name: str = "auto", threads: int = 0) -> torch.device:
    """``auto`` uses CUDA when present; ``threads`` > 0 caps CPU threads. Denormal floats are
    flushed to zero: a saturated sigmoid otherwise slows CPU training several-fold."""
    limit_cpu_threads(threads)
    torch.set_flush_denormal(True)
    check_device_name(name)
    if name == "cuda" and not torch.cuda.is_available():
        raise CvdError("--device cuda was asked for but no CUDA device is available", hint="use --device auto or cpu")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    return torch.device(name)


@contextlib.contextmanager
def task_threads(device: torch.device, tasks: int) -> Iterator[ThreadPoolExecutor | None]:
    """A pool of one thread per task (at most one per CPU thread) that share torch's CPU threads
    out between them while the block runs, or None where that cannot help (a GPU, one thread, one
    task). Small convolutions use several cores badly: on 2 AVX2 cores the warm start ran 17-23 %
    shorter with its two frames' passes side by side, a thread each, than with torch's two threads
    on one pass of both (docs/notes/2026-12-22-warm-start-threads.md)."""
    threads = torch.get_num_threads()
    workers = min(threads, tasks)
    if device.type != "cpu" or workers < 2:
        yield None
        return
    torch.set_num_threads(max(1, threads // workers))
    try:  # flushing denormals is a per-thread setting (select_device sets it in the main thread)
        with ThreadPoolExecutor(workers, initializer=torch.set_flush_denormal, initargs=(True,)) as pool:
            yield pool
    finally:
        torch.set_num_threads(threads)


@functools.lru_cache(maxsize=1)
def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")  # runs ldconfig: once per process
    return ctypes.CDLL(name) if name else None


def release_free_memory() -> None:
    """Hand the C heap's freed pages back to the OS (glibc's ``malloc_trim``; elsewhere nothing):
    a stage's many frame-sized tensors otherwise stay resident after it ends."""
    libc = _libc()
    if libc is not None and hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)


def proc_status_mb(field: str) -> float | None:
    """A memory figure of this process from /proc/self/status (VmRSS: now, VmHWM: peak), in MB;
    None where there is no such file or field."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def cpu_ticks() -> tuple[int, int] | None:
    """(stolen, total) CPU ticks of this machine since boot from ``/proc/stat``, or None where
    there is none. The stolen ticks are those a hypervisor gave to other machines while this one
    had work: a share of them over a run is how much its wall-clock times are inflated."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    except (OSError, ValueError):
        return None
    return (fields[7], sum(fields)) if len(fields) == 8 else None


def native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bfloat16 convolutions natively (CUDA with bf16, or a CPU with
    AMX or AVX512-BF16); elsewhere bf16 is emulated and slower than float32."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    try:
        return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    except AttributeError:  # a torch without these probes
        return False


def autocast_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of training passes for ``precision`` ("auto": bf16 where native,
    else float32), or None for plain float32."""
    if precision not in PRECISIONS:
        raise CvdError(f"unknown precision {precision!r}", hint=f"choose one of {', '.join(PRECISIONS)}")
    if precision == "bf16" or (precision == "auto" and native_bf16(device)):
        return torch.bfloat16
    return None


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo; elsewhere the platform's processor string)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def cpu_instruction_set() -> str:
    """The vector instruction set torch's CPU kernels use, with bfloat16 support: "AVX2",
    "AVX-512", "AVX-512 + BF16" or "AVX-512 + AMX" (timings differ by machine along these lines)."""
    level = {"AVX2": "AVX2", "AVX512": "AVX-512"}.get(torch.backends.cpu.get_cpu_capability(),
                                                      torch.backends.cpu.get_cpu_capability())
    try:
        if torch.cpu._is_amx_tile_supported():
            return f"{level} + AMX"
        if torch.cpu._is_avx512_bf16_supported():
            return f"{level} + BF16"
    except AttributeError:  # a torch without these probes
        pass
    return level


def machine_summary(device: torch.device | None) -> dict:
    """What ran the work, for reports next to every timing: the device (None: the CPU), the CPU's
    model, its instruction set and threads (and the GPU's name on CUDA)."""
    device = device or torch.device("cpu")
    out = {"device": device.type, "cpu": cpu_model(), "instruction_set": cpu_instruction_set(),
           "threads": torch.get_num_threads()}
    if device.type == "cuda":
        out["gpu"] = torch.cuda.get_device_name(device)
    return out
