"""The Mitsuba variant and, for LLVM, the kernels' target ISA: chosen once per process, before the first kernel.

This module owns that state (the selected variant and its ISA record); every other render module
asks :func:`select_variant` for it, so the LLVM target is pinned before anything compiles.
"""

from __future__ import annotations

import os

from uwbench.core.errors import RunError

_VARIANT: str | None = None


class RenderError(RunError):
    pass


def _gpu_present() -> bool:
    if os.environ.get("CUDA_VISIBLE_DEVICES", None) == "":
        return False
    return any(os.path.exists(p) for p in ("/dev/nvidia0", "/dev/nvidiactl"))


# The portable LLVM target: Haswell's ISA (x86-64-v3: AVX2, FMA, BMI) at 8 float lanes, which every
# x86-64 CPU sold since 2015 runs. Measured (1 sun2024-tilted@0.25 view): at a fixed vector width
# the target CPU and features do not change a bit (rocketlake = haswell at 8 and 4 lanes,
# rocketlake = skylake-avx512 at 16), while the width does (16 vs 8 vs 4: ~900 edge pixels differ
# by up to 0.0033, corners by up to 5e-4 px). drjit's default width is the host's register size,
# so without the pin an AVX-512 and an AVX2 machine render different bits. Not verified on a second
# CPU model: Embree (Mitsuba's ray tracer for llvm) picks its own ISA at run time, so renders may
# still differ across CPUs in the last bits; the gate's tolerances do not rely on bit identity.
PORTABLE_CPU = "haswell"
PORTABLE_WIDTH = 8
_PORTABLE_NEEDS = ("+avx2", "+fma")  # llvm.fma without hardware FMA aborts the process (drjit 1.5)
LLVM_WIDTHS = (4, 8, 16)

_ISA: dict | None = None


def _drjit_core():
    """libdrjit-core.so's target API via ctypes: drjit's Python module does not wrap it.

    The symbols are C++ (mangled) functions of drjit 1.5: jit_llvm_set_target(const char *cpu,
    const char *features, uint32_t width), jit_llvm_target_cpu(), jit_llvm_target_features(),
    jit_llvm_vector_width().
    """
    import ctypes

    import drjit as dr

    lib = ctypes.CDLL(os.path.join(os.path.dirname(dr.__file__), "libdrjit-core.so"))
    try:
        api = {
            "set": lib._Z19jit_llvm_set_targetPKcS0_j,
            "cpu": lib._Z19jit_llvm_target_cpuv,
            "features": lib._Z24jit_llvm_target_featuresv,
            "width": lib._Z21jit_llvm_vector_widthv,
        }
    except AttributeError as exc:
        raise RenderError(
            f"drjit {dr.__version__}: libdrjit-core.so lacks the LLVM target API ({exc}); set UWBENCH_LLVM_TARGET=native "
            "to render with drjit's own target"
        ) from None
    api["set"].argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_uint32]
    api["set"].restype = None
    api["cpu"].restype = api["features"].restype = ctypes.c_char_p
    api["width"].restype = ctypes.c_uint32
    return api


def _llvm_isa(api) -> dict:
    return {
        "backend": "llvm",
        "target_cpu": (api["cpu"]() or b"").decode(),
        "target_features": (api["features"]() or b"").decode(),
        "vector_width": int(api["width"]()),
    }


def _pin_llvm_target() -> dict:
    """Set the LLVM target before the first render kernel; returns the ISA record (truth.json, cache key).

    UWBENCH_LLVM_TARGET: ``portable`` (default: PORTABLE_CPU, no extra features) or ``native``
    (drjit's host target). UWBENCH_LLVM_WIDTH: 4, 8 or 16 float lanes (default 8 portable, the host's
    native). A CPU without AVX2/FMA falls back to native, with a warning, since the portable kernels
    would not run there. drjit keys its on-disk kernel cache (~/.drjit) by a hash of the kernel's
    IR, which holds the target CPU, features and vector types: a kernel compiled for one target is
    never reused for another (checked: each target compiled its own kernels into a shared cache and
    rendered the same bits as with a fresh one).
    """
    import logging

    api = _drjit_core()
    native = _llvm_isa(api)
    if not native["target_cpu"]:
        return native  # the LLVM backend did not load: the first kernel reports why
    mode = os.environ.get("UWBENCH_LLVM_TARGET", "portable").strip() or "portable"
    if mode not in ("portable", "native"):
        raise RenderError(f"UWBENCH_LLVM_TARGET={mode!r}: must be 'portable' (default) or 'native'")
    width_env = os.environ.get("UWBENCH_LLVM_WIDTH", "").strip()
    width = None
    if width_env:
        if width_env not in {str(w) for w in LLVM_WIDTHS}:
            raise RenderError(f"UWBENCH_LLVM_WIDTH={width_env!r}: must be one of {', '.join(map(str, LLVM_WIDTHS))}")
        width = int(width_env)
        # Wider than the hardware registers makes LLVM abort the process ("Do not know how to split").
        if width > native["vector_width"]:
            raise RenderError(
                f"UWBENCH_LLVM_WIDTH={width}: this CPU's registers hold {native['vector_width']} floats; "
                f"use {native['vector_width']} or less"
            )
    if mode == "portable" and not all(f in native["target_features"].split(",") for f in _PORTABLE_NEEDS):
        logging.getLogger("uwbench.render").warning(
            "CPU %s lacks AVX2/FMA: rendering with its native LLVM target; pixels may differ from other machines in the last bits",
            native["target_cpu"],
        )
        mode = "native"
    if mode == "portable":
        api["set"](PORTABLE_CPU.encode(), None, width or PORTABLE_WIDTH)
    elif width is not None:
        api["set"](native["target_cpu"].encode(), native["target_features"].encode(), width)
    isa = _llvm_isa(api)
    isa.update(mode=mode, host_cpu=native["target_cpu"])
    return isa


def select_variant() -> str:
    """Choose and set the Mitsuba variant once: UWBENCH_VARIANT, else cuda (GPU), else llvm.

    For llvm the LLVM target is pinned first (see _pin_llvm_target), so the vector width, which
    changes the pixels' last bits, does not depend on the CPU.
    """
    global _VARIANT, _ISA
    import mitsuba as mi

    if _VARIANT is not None:
        return _VARIANT
    wanted = os.environ.get("UWBENCH_VARIANT")
    candidates = [wanted] if wanted else (["cuda_ad_rgb"] if _gpu_present() else []) + ["llvm_ad_rgb"]
    errors = []
    for variant in candidates:
        if variant not in mi.variants():
            errors.append(f"{variant}: not in this Mitsuba build")
            continue
        try:
            isa = _pin_llvm_target() if variant.startswith("llvm") else {"backend": variant.split("_")[0]}
            mi.set_variant(variant)
            import drjit as dr

            dr.eval(mi.Float(1.0) + 1.0)  # the first kernel is where a missing libLLVM/CUDA fails
            _VARIANT, _ISA = variant, isa
            return variant
        except RenderError:
            raise  # a bad UWBENCH_LLVM_* setting: say so rather than try another backend
        except Exception as exc:  # noqa: BLE001 - report every backend that failed
            errors.append(f"{variant}: {exc}")
    raise RenderError(
        "no vectorised Mitsuba variant works here ("
        + "; ".join(errors)
        + "). llvm_ad_rgb needs libLLVM >= 17: on Debian/Ubuntu `apt-get install libllvm19` "
        "(or point DRJIT_LIBLLVM_PATH at libLLVM.so)."
    )


def isa() -> dict:
    """What the render kernels were compiled for: backend and, for llvm, target CPU, features, width."""
    select_variant()
    return dict(_ISA)


def mitsuba_versions() -> dict:
    import drjit as dr
    import mitsuba as mi

    return {"mitsuba": mi.__version__, "drjit": dr.__version__, "variant": select_variant(), "isa": isa()}
