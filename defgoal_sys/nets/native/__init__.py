"""Compiled PointConv inner loops (``pointconv_kernels.c``), built at install time.

The inference fast path of :mod:`defgoal_sys.nets.pointconv` calls six fused entry points
through ``ctypes`` when they are available, and its torch/NumPy implementation otherwise.
Per cloud, each runs one layer step in one call, so that a layer costs a few foreign calls
instead of some thirty torch, NumPy and ctypes operations (2-core Zen 5: the DefGoalNet
forward in 0.79 of its time before, alternating blocks of two processes; see the README):

* :func:`sq_distances` -- the cloud's squared distances, in the torch fast path's float
  operations (bit-identical where measured).
* :func:`layer_grouping` -- a kNN layer's densities, FPS centroids, centroid sub-matrices,
  kNN groups and group geometry; :func:`group_all_grouping` the group-all layer's.
* :func:`layer_features` -- the first Linear per point, the weight and density nets, the
  first GroupNorm's statistics (closed form) and the weighted neighbour sum;
  :func:`group_all_features` the same for the group-all layer. Their parameters come in
  one :class:`LayerParameters` block.
* :func:`aggregate_norm_relu` -- the aggregate block's GroupNorm and ReLU after its product.

Inside them run the kernels below, which stay callable on their own (tests and the
benchmark's ``native_part`` lines compare each with the torch code it replaces;
:func:`group_statistics`, the direct form of the first GroupNorm's sums, is no longer on
the path: the closed form costs less):

* :func:`farthest_point_sample` -- each layer's centroids, the same indices as the NumPy
  FPS loop of :mod:`defgoal_sys.ops.farthest_point_sample`.
* :func:`knn_select` -- the ``k`` smallest entries of every row (the kNN grouping), ties
  broken by the lower index.
* :func:`neighbour_weights` -- the weight net times the density net's scale per neighbour,
  with GroupNorm statistics over the whole cloud, in one call (also for the group-all
  layer).
* :func:`combine` -- ``sum_k weights * relu(points[index] + shift)`` per centroid.
* :func:`group_statistics` -- sum and sum of squares of ``points[index] - offsets`` (the
  first layer's GroupNorm statistics).
* :func:`inverse_density` -- the inverse Gaussian kernel density of every row of squared
  distances (a vectorised ``exp``, fused with the scaling, clamp and mean).
* :func:`group_geometry` -- each group's coordinates relative to its centroid and its
  densities over the group maximum (bit-identical to the torch code).

Build: at install time (``scripts/setup.sh`` runs ``python -m defgoal_sys.nets.native``)
the C file is compiled with the system C compiler (``$CC``, else ``cc``) once per fixed ISA
level of :data:`VARIANTS` (``-O3 -march=x86-64-v4 -mprefer-vector-width=512`` and
``-O3 -march=x86-64-v3``, never ``-march=native``), so the code, and the float results, do
not depend on the host that built it. The libraries go to a cache directory
(``$DEFGOAL_SYS_NATIVE_CACHE``, else ``$XDG_CACHE_HOME/defgoal_sys/native``, else
``~/.cache/defgoal_sys/native``), named by variant and by a digest of the source and the
flags; each is written to a temporary name and renamed, so concurrent processes never load
a half-written file. At run time the loader picks the best variant the CPU supports
(:func:`cpu_variant`, from ``/proc/cpuinfo``) and only loads it: nothing is compiled or
downloaded then. A process that finds no built library for its CPU (or a CPU below
x86-64-v3) logs one warning and keeps the torch path. ``DEFGOAL_SYS_NATIVE=0`` turns the
kernels off; ``DEFGOAL_SYS_NATIVE_LANES=8|16`` forces the C code's vector width in the
libraries built and loaded (the tests build the 16-lane code on AVX2 CPUs too).

The kernels take contiguous CPU buffers of one cloud and check sizes; callers (the fast
path) have validated values (no NaN) already. They compute what the torch path computes,
to float rounding: ``tests/nets/test_native_kernels.py`` compares them with it.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

LOGGER = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("pointconv_kernels.c")
COMMON_FLAGS = ("-O3", "-fPIC", "-shared")
# The fixed ISA levels the kernels are built for (x86-64 micro-architecture levels), best
# first, each with its compiler flags and the CPU flags (``/proc/cpuinfo``) it needs; the
# loader picks the first the CPU supports. A CPU below x86-64-v3, or another
# architecture, keeps the torch path.
_V3_CPU_FLAGS = frozenset({"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"})
VARIANTS: dict[str, tuple[tuple[str, ...], frozenset[str]]] = {
    "x86-64-v4": (("-march=x86-64-v4", "-mprefer-vector-width=512"),
                  _V3_CPU_FLAGS | {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}),
    "x86-64-v3": (("-march=x86-64-v3",), _V3_CPU_FLAGS),
}
ENABLE_VARIABLE = "DEFGOAL_SYS_NATIVE"
# Forces the C code's vector width (8 or 16 float lanes) instead of the variant's (tests).
LANES_VARIABLE = "DEFGOAL_SYS_NATIVE_LANES"
CACHE_VARIABLE = "DEFGOAL_SYS_NATIVE_CACHE"
# Sizes the C code supports (see pointconv_kernels.c). LANES is the multiple the callers
# guarantee; the C code works in 16 lanes with AVX-512 and in 8 otherwise.
MAX_WIDTH = 16
LANES = 16
WEIGHT_OUT = 16


class NativeKernelError(RuntimeError):
    """The compiled kernels could not be built, or a kernel rejected its sizes."""


def _compiler() -> str | None:
    compiler = os.environ.get("CC") or "cc"
    return shutil.which(compiler)


def _cpuinfo_value(key: str) -> str | None:
    """The first ``key : value`` line's value in ``/proc/cpuinfo``, or ``None``."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(key):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def _cpu_flags() -> str:
    return _cpuinfo_value("flags") or platform.processor()


def _forced_lanes() -> int | None:
    """The lane count ``$DEFGOAL_SYS_NATIVE_LANES`` forces (8 or 16), or ``None``."""
    value = os.environ.get(LANES_VARIABLE)
    if not value:
        return None
    if value not in ("8", "16"):
        raise NativeKernelError(f"${LANES_VARIABLE}: expected 8 or 16, got {value!r}")
    return int(value)


def _is_x86_64() -> bool:
    return platform.machine().lower() in ("x86_64", "amd64")


def cpu_variant() -> str | None:
    """The best :data:`VARIANTS` entry this CPU runs, or ``None`` (the torch path)."""
    if not _is_x86_64():
        return None
    flags = set(_cpu_flags().split())
    return next((name for name, (_, needed) in VARIANTS.items() if needed <= flags), None)


def variant_flags(variant: str) -> tuple[str, ...]:
    """The compiler flags of ``variant``, plus the forced lane count if one is set."""
    lanes = _forced_lanes()
    flags = (*COMMON_FLAGS, *VARIANTS[variant][0])
    return flags if lanes is None else (*flags, f"-DPOINTCONV_LANES={lanes}")


def cache_dir() -> Path:
    """Directory that holds the built libraries."""
    if os.environ.get(CACHE_VARIABLE):
        return Path(os.environ[CACHE_VARIABLE])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "defgoal_sys" / "native"


def library_path(variant: str) -> Path:
    """Where the library of ``variant`` built from this source lives in :func:`cache_dir`."""
    digest = hashlib.sha256()
    for part in (SOURCE.read_bytes(), " ".join(variant_flags(variant)).encode()):
        digest.update(part)
        digest.update(b"\0")
    return cache_dir() / f"pointconv_kernels_{variant}_{digest.hexdigest()[:16]}.so"


def build(force: bool = False) -> list[Path]:
    """Compiles every variant into the cache (those not there yet); returns their paths.

    Run at install time (``scripts/setup.sh``, ``python -m defgoal_sys.nets.native``);
    the loader never compiles.

    Args:
        force: Rebuild even where the cached library exists.

    Raises:
        NativeKernelError: Not an x86-64 machine, no C compiler, or the compiler failed
            (its output is included).
    """
    if not _is_x86_64():
        raise NativeKernelError(f"the kernels are built for x86-64 only, not {platform.machine()}")
    compiler = _compiler()
    if compiler is None:
        raise NativeKernelError(f"no C compiler found (tried ${{CC}} or 'cc' on PATH) to build {SOURCE.name}")
    return [_build_variant(compiler, variant, force) for variant in VARIANTS]


def _build_variant(compiler: str, variant: str, force: bool) -> Path:
    """Compiles one variant (unless cached) into :func:`library_path` (see :func:`build`)."""
    target = library_path(variant)
    if target.exists() and not force:
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent) as scratch:
        temporary = Path(scratch) / target.name
        result = subprocess.run(
            [compiler, *variant_flags(variant), "-o", str(temporary), str(SOURCE), "-lm"],
            capture_output=True, text=True, check=False,
        )
        if result.returncode != 0:
            raise NativeKernelError(
                f"building {SOURCE.name} ({variant}) failed ({compiler}, exit {result.returncode}):\n"
                f"{result.stderr.strip()}"
            )
        os.replace(temporary, target)
    LOGGER.info("built %s", target)
    return target


_FLOAT_P = ctypes.POINTER(ctypes.c_float)
_FLOAT_PP = ctypes.POINTER(_FLOAT_P)
# Tensor buffers are passed as addresses (their dtype is checked by _pointer).
_BUFFER = ctypes.c_void_p
_INT_P = ctypes.POINTER(ctypes.c_int)
_DOUBLE_P = ctypes.POINTER(ctypes.c_double)


@functools.cache
def _library() -> ctypes.CDLL | None:
    """The loaded library, or ``None`` when disabled or unbuildable (logged once)."""
    if os.environ.get(ENABLE_VARIABLE, "1") == "0":
        LOGGER.info("compiled PointConv kernels disabled by %s=0", ENABLE_VARIABLE)
        return None
    variant = cpu_variant()
    if variant is None:
        LOGGER.info("no compiled PointConv kernels for this CPU (%s), using the torch path", platform.machine())
        return None
    try:
        path = library_path(variant)
    except NativeKernelError as error:
        LOGGER.warning("compiled PointConv kernels unavailable, using the torch path: %s", error)
        return None
    if not path.exists():
        LOGGER.warning("compiled PointConv kernels not built (no %s; scripts/setup.sh or "
                       "python -m defgoal_sys.nets.native builds them), using the torch path", path)
        return None
    try:
        library = ctypes.CDLL(str(path))
    except OSError as error:
        LOGGER.warning("compiled PointConv kernels unavailable, using the torch path: %s", error)
        return None
    library.vector_lanes.argtypes = []
    library.vector_lanes.restype = ctypes.c_int
    library.knn_select.argtypes = [_BUFFER, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, _BUFFER, _BUFFER]
    library.knn_select.restype = ctypes.c_int
    mlp = [ctypes.c_int, _INT_P, _FLOAT_PP, _FLOAT_PP, _FLOAT_PP, _FLOAT_PP, _DOUBLE_P]
    library.neighbour_weights.argtypes = [_BUFFER, _BUFFER, ctypes.c_int64, *mlp, *mlp, _BUFFER, ctypes.c_float,
                                          _BUFFER, _BUFFER]
    library.neighbour_weights.restype = ctypes.c_int
    library.combine.argtypes = [_BUFFER, _BUFFER, _BUFFER, _BUFFER, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, _BUFFER]
    library.combine.restype = ctypes.c_int
    library.group_statistics.argtypes = [_BUFFER, _BUFFER, _BUFFER, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64,
                                         _DOUBLE_P]
    library.group_statistics.restype = ctypes.c_int
    library.inverse_density.argtypes = [_BUFFER, ctypes.c_int64, ctypes.c_int64, ctypes.c_float, _BUFFER]
    library.inverse_density.restype = ctypes.c_int
    library.group_geometry.argtypes = [_BUFFER, _BUFFER, _BUFFER, _BUFFER, ctypes.c_int64, ctypes.c_int64,
                                       _BUFFER, _BUFFER]
    library.group_geometry.restype = ctypes.c_int
    library.farthest_point_sample.argtypes = [_BUFFER, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, _BUFFER,
                                              _BUFFER]
    library.farthest_point_sample.restype = ctypes.c_int
    library.sq_distances.argtypes = [_BUFFER, ctypes.c_int64, _BUFFER, _BUFFER]
    library.sq_distances.restype = ctypes.c_int
    library.layer_grouping.argtypes = [_BUFFER, _BUFFER, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64,
                                       ctypes.c_float, *[_BUFFER] * 9]
    library.layer_grouping.restype = ctypes.c_int
    library.group_all_grouping.argtypes = [_BUFFER, _BUFFER, ctypes.c_int64, ctypes.c_float, *[_BUFFER] * 4]
    library.group_all_grouping.restype = ctypes.c_int
    library.layer_features.argtypes = [ctypes.c_void_p, _BUFFER, _BUFFER, ctypes.c_int64, _BUFFER, _BUFFER,
                                       ctypes.c_int64, ctypes.c_int64, *[_BUFFER] * 6]
    library.layer_features.restype = ctypes.c_int
    library.group_all_features.argtypes = [ctypes.c_void_p, _BUFFER, _BUFFER, ctypes.c_int64, *[_BUFFER] * 6]
    library.group_all_features.restype = ctypes.c_int
    library.aggregate_norm_relu.argtypes = [ctypes.c_void_p, _BUFFER, ctypes.c_int64]
    library.aggregate_norm_relu.restype = ctypes.c_int
    return library


def available() -> bool:
    """Whether the compiled kernels can be used in this process."""
    return _library() is not None


def compiled_lanes() -> int | None:
    """The float lanes per vector of the loaded kernels (8 or 16), or ``None`` without them."""
    library = _library()
    return None if library is None else int(library.vector_lanes())


def cpu_description() -> dict[str, object]:
    """The CPU model, its widest vector extension and the kernels' lane count (for benchmarks).

    Returns:
        ``{"cpu_model": str, "vector_isa": "avx512" | "avx2" | "other", "native_lanes": 16 | 8}``
        (``native_lanes`` is what the C code compiles to in the variant this CPU loads,
        :func:`cpu_variant`, or what ``$DEFGOAL_SYS_NATIVE_LANES`` forces).
    """
    model = _cpuinfo_value("model name") or platform.processor() or "unknown"
    flags = set(_cpu_flags().split())
    isa = "avx512" if "avx512f" in flags else "avx2" if "avx2" in flags else "other"
    try:
        lanes = _forced_lanes()
    except NativeKernelError:
        lanes = None
    if lanes is None:
        lanes = 16 if cpu_variant() == "x86-64-v4" else 8
    return {"cpu_model": model, "vector_isa": isa, "native_lanes": lanes, "kernel_variant": cpu_variant()}


def _pointer(tensor: torch.Tensor, dtype: torch.dtype, name: str) -> int:
    """The address of a checked tensor buffer, for a ``_BUFFER`` argument (ctypes converts a
    plain integer faster than it builds a typed pointer; ~100 buffers cross per DefGoalNet
    forward)."""
    if tensor.dtype != dtype or tensor.device.type != "cpu" or not tensor.is_contiguous():
        raise ValueError(f"native kernel: {name} must be a contiguous CPU {dtype} tensor, got "
                         f"{tensor.dtype} on {tensor.device} (contiguous={tensor.is_contiguous()})")
    return tensor.data_ptr()


def _check(status: int, kernel: str) -> None:
    if status != 0:
        raise NativeKernelError(f"{kernel}: unsupported sizes")


def knn_select(rows: torch.Tensor, k: int, out: torch.Tensor | None = None) -> torch.Tensor:
    """Indices of the ``k`` smallest entries of every row, ties broken by the lower index.

    Args:
        rows: ``(S, N)`` contiguous float32 values (e.g. squared distances), no NaN.
        k: ``1 <= k <= N``.
        out: Optional contiguous ``(S, k)`` int64 result buffer.

    Returns:
        ``(S, k)`` int64 indices into ``N``, in no set order within a row.
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    if rows.ndim != 2 or not 1 <= k <= rows.shape[1]:
        raise ValueError(f"knn_select: expected (S, N) rows and 1 <= k <= N, got {tuple(rows.shape)} and k={k}")
    if out is None:
        out = torch.empty(rows.shape[0], k, dtype=torch.int64)
    if out.shape != (rows.shape[0], k):
        raise ValueError(f"knn_select: expected out {(rows.shape[0], k)}, got {tuple(out.shape)}")
    work = torch.empty(2 * (rows.shape[1] + LANES), dtype=torch.int32)  # keys, then the partition's indices
    status = library.knn_select(_pointer(rows, torch.float32, "rows"), rows.shape[0], rows.shape[1], k,
                                work.data_ptr(), _pointer(out, torch.int64, "out"))
    _check(status, "knn_select")
    return out


def _float_array(tensor: torch.Tensor, copied: list[torch.Tensor]) -> np.ndarray:
    """A contiguous float32 array of ``tensor``: a view of its memory where it is one already
    (so in-place updates show), else a copy (``tensor`` is then appended to ``copied``)."""
    array = np.ascontiguousarray(tensor.detach().numpy(), dtype=np.float32)
    if array.ctypes.data != tensor.data_ptr():
        copied.append(tensor)
    return array


class MlpParameters:
    """The ctypes view of a Linear -> GroupNorm(1) -> ReLU stack's parameters.

    Built from the module's tensors (float32 copies, float64 eps); rebuilt by the caller
    when the parameters change (see :func:`mlp_parameters`).
    """

    def __init__(self, linears: Sequence[torch.nn.Linear], norms: Sequence[torch.nn.GroupNorm]) -> None:
        widths = [linear.out_features for linear in linears]
        inputs = [linear.in_features for linear in linears]
        if (not 1 <= len(widths) <= 4 or len(norms) != len(widths) or max(widths + inputs) > MAX_WIDTH
                or inputs[1:] != widths[:-1] or [norm.num_channels for norm in norms] != widths):
            raise ValueError(f"native kernel: expected 1-4 chained blocks of width <= {MAX_WIDTH}, got "
                             f"inputs {inputs}, widths {widths}")
        self.in_width = inputs[0]
        self.out_width = widths[-1]
        self._arrays = []
        # The tensors whose values this block holds as copies (not views of their memory):
        # a caller that caches the block must rebuild it when one of them changes in place.
        self.copied: list[torch.Tensor] = []

        def floats(tensors: Sequence[torch.Tensor]) -> ctypes.Array:
            arrays = [_float_array(t, self.copied) for t in tensors]
            self._arrays.extend(arrays)
            return (_FLOAT_P * len(arrays))(*[a.ctypes.data_as(_FLOAT_P) for a in arrays])

        self.depth = len(widths)
        self.widths = (ctypes.c_int * len(widths))(*widths)
        self.weights = floats([linear.weight for linear in linears])
        self.biases = floats([linear.bias for linear in linears])
        self.gammas = floats([norm.weight for norm in norms])
        self.betas = floats([norm.bias for norm in norms])
        self.eps = (ctypes.c_double * len(widths))(*[float(norm.eps) for norm in norms])

    def arguments(self) -> tuple:
        """The seven ctypes arguments of one MLP in ``neighbour_weights``."""
        return (self.depth, self.widths, self.weights, self.biases, self.gammas, self.betas, self.eps)


def mlp_parameters(module: torch.nn.Module, linears: Sequence[torch.nn.Linear],
                   norms: Sequence[torch.nn.GroupNorm]) -> MlpParameters:
    """:class:`MlpParameters` of ``module``, cached until one of its parameters changes.

    The cache key is every parameter's identity and version counter (optimiser steps and
    ``load_state_dict`` bump it), as for :func:`defgoal_sys.nets.pointconv_fast._float64_parameters`.
    """
    tensors = [p for layer in (*linears, *norms) for p in (layer.weight, layer.bias)]
    key = tuple((id(t), t._version) for t in tensors)
    cache = module.__dict__.get("_native_mlp_cache")
    if cache is None or cache[0] != key:
        cache = (key, MlpParameters(linears, norms), tensors)
        module.__dict__["_native_mlp_cache"] = cache
    return cache[1]


def neighbour_weights_work_size(length: int) -> int:
    """Float32 entries of :func:`neighbour_weights`' work space for ``length`` neighbours."""
    return 2 * MAX_WIDTH * (length + 64)  # rows padded by 64 floats (pre_stride in the C file)


def neighbour_weights(relative: torch.Tensor, density: torch.Tensor, weight_net: MlpParameters,
                      density_net: MlpParameters, density_out: tuple[torch.Tensor, float],
                      out: torch.Tensor | None = None, work: torch.Tensor | None = None) -> torch.Tensor:
    """Weight-net outputs times density-net scales for every neighbour of one cloud.

    Args:
        relative: ``(L, 3)`` contiguous float32 neighbour-minus-centroid coordinates
            (neighbour-major, as :func:`group_geometry` writes them), ``L`` a multiple of 16.
        density: ``(L,)`` contiguous float32 normalised inverse densities.
        weight_net: The weight net's parameters (last width 16).
        density_net: The density net's hidden blocks.
        density_out: The density net's final ``Linear(width, 1)`` as (contiguous float32
            weight ``(1, width)``, bias).
        out: Optional contiguous ``(L, 16)`` float32 buffer.
        work: Optional contiguous float32 work space of ``neighbour_weights_work_size(L)``
            entries (the blocks' stored pre-activations; contents undefined).

    Returns:
        ``(L, 16)`` float32 weights, neighbour-major (the layout :func:`combine` reads).
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    length = relative.shape[0]
    if relative.shape != (length, 3) or density.shape != (length,) or length < 1 or length % LANES:
        raise ValueError(f"neighbour_weights: expected (L, 3) and (L,) with L a multiple of {LANES}, "
                         f"got {tuple(relative.shape)} and {tuple(density.shape)}")
    if out is None:
        out = torch.empty(length, WEIGHT_OUT)
    if out.shape != (length, WEIGHT_OUT):
        raise ValueError(f"neighbour_weights: expected out ({length}, {WEIGHT_OUT}), got {tuple(out.shape)}")
    work_size = neighbour_weights_work_size(length)
    if work is None:
        work = torch.empty(work_size)
    if work.numel() < work_size:
        raise ValueError(f"neighbour_weights: expected work of at least {work_size} entries, got {work.numel()}")
    out_weight, out_bias = density_out
    if (weight_net.in_width, weight_net.out_width, density_net.in_width) != (3, WEIGHT_OUT, 1) or (
            tuple(out_weight.shape) != (1, density_net.out_width)):
        raise ValueError(f"neighbour_weights: expected a 3 -> ... -> {WEIGHT_OUT} weight net, a 1 -> ... -> w "
                         f"density net and a (1, w) output weight, got {weight_net.in_width} -> "
                         f"{weight_net.out_width}, {density_net.in_width} -> {density_net.out_width} and "
                         f"{tuple(out_weight.shape)}")
    status = library.neighbour_weights(
        _pointer(relative, torch.float32, "relative"), _pointer(density, torch.float32, "density"), length,
        *weight_net.arguments(), *density_net.arguments(),
        _pointer(out_weight, torch.float32, "density_out weight"), float(out_bias),
        _pointer(work, torch.float32, "work"), _pointer(out, torch.float32, "out"),
    )
    _check(status, "neighbour_weights")
    return out


def combine(points: torch.Tensor, shift: torch.Tensor, index: torch.Tensor, weights: torch.Tensor,
            out: torch.Tensor) -> torch.Tensor:
    """``out[s, w, c] = sum_k weights[s K + k, w] * relu(points[index[s, k], c] + shift[s, c])``.

    Args:
        points: ``(N, C)`` contiguous float32, ``C`` a multiple of 16.
        shift: ``(S, C)`` contiguous float32.
        index: ``(S, K)`` contiguous int64 indices into ``N`` (not checked: callers pass kNN
            indices of this cloud).
        weights: ``(S K, 16)`` contiguous float32 (as :func:`neighbour_weights` writes them).
        out: ``(S, 16, C)`` contiguous float32 result buffer.

    Returns:
        ``out``.
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    num_centroids, group_size = index.shape
    channels = points.shape[1]
    if (shift.shape != (num_centroids, channels) or weights.shape != (num_centroids * group_size, WEIGHT_OUT)
            or out.shape != (num_centroids, WEIGHT_OUT, channels) or channels % LANES):
        raise ValueError(f"combine: inconsistent shapes points {tuple(points.shape)}, shift {tuple(shift.shape)}, "
                         f"index {tuple(index.shape)}, weights {tuple(weights.shape)}, out {tuple(out.shape)}")
    status = library.combine(
        _pointer(points, torch.float32, "points"), _pointer(shift, torch.float32, "shift"),
        _pointer(index, torch.int64, "index"), _pointer(weights, torch.float32, "weights"),
        num_centroids, group_size, channels, _pointer(out, torch.float32, "out"),
    )
    _check(status, "combine")
    return out


def group_statistics(points: torch.Tensor, offsets: torch.Tensor, index: torch.Tensor) -> tuple[float, float]:
    """Sum and sum of squares of ``points[index[s, k], c] - offsets[s, c]`` over ``s, k, c``.

    Args:
        points: ``(N, C)`` contiguous float32, ``C`` a multiple of 16.
        offsets: ``(S, C)`` contiguous float32.
        index: ``(S, K)`` contiguous int64 indices into ``N`` (not checked, as in :func:`combine`).

    Returns:
        ``(sum, sum_of_squares)`` as floats (float64 accumulation across centroids).
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    num_centroids, group_size = index.shape
    channels = points.shape[1]
    if offsets.shape != (num_centroids, channels) or channels % LANES:
        raise ValueError(f"group_statistics: inconsistent shapes points {tuple(points.shape)}, "
                         f"offsets {tuple(offsets.shape)}, index {tuple(index.shape)}")
    result = (ctypes.c_double * 2)()
    status = library.group_statistics(
        _pointer(points, torch.float32, "points"), _pointer(offsets, torch.float32, "offsets"),
        _pointer(index, torch.int64, "index"), num_centroids, group_size, channels, result,
    )
    _check(status, "group_statistics")
    return float(result[0]), float(result[1])


def inverse_density(sq_distances: torch.Tensor, bandwidth: float, out: torch.Tensor | None = None) -> torch.Tensor:
    """``1 / mean_j exp(max(-d_ij / (2 h^2), -80))`` for every row of squared distances.

    The same function as :func:`defgoal_sys.ops.kernel_density.inverse_kernel_density` (its
    clamp included), to a few float32 ulp: the kernel's ``exp`` is a polynomial, not
    libm's.

    Args:
        sq_distances: ``(R, M)`` contiguous float32 squared distances, no NaN.
        bandwidth: Kernel bandwidth ``h`` (units of the coordinates), > 0.
        out: Optional contiguous ``(R,)`` float32 result buffer.

    Returns:
        ``(R,)`` inverse densities, in ``[1, M]``.
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    if sq_distances.ndim != 2 or sq_distances.shape[1] < 1 or not bandwidth > 0:
        raise ValueError(f"inverse_density: expected (R, M) distances with M >= 1 and a bandwidth > 0, got "
                         f"{tuple(sq_distances.shape)} and {bandwidth}")
    if out is None:
        out = torch.empty(sq_distances.shape[0])
    if out.shape != (sq_distances.shape[0],):
        raise ValueError(f"inverse_density: expected out ({sq_distances.shape[0]},), got {tuple(out.shape)}")
    status = library.inverse_density(_pointer(sq_distances, torch.float32, "sq_distances"), sq_distances.shape[0],
                                     sq_distances.shape[1], -0.5 / (bandwidth * bandwidth),
                                     _pointer(out, torch.float32, "out"))
    _check(status, "inverse_density")
    return out


def group_geometry(xyz: torch.Tensor, new_xyz: torch.Tensor, index: torch.Tensor, inverse_density: torch.Tensor,
                   relative: torch.Tensor, density_input: torch.Tensor) -> None:
    """Relative coordinates and normalised densities of every kNN group, into the buffers.

    ``relative[s, k] = xyz[index[s, k]] - new_xyz[s]`` and ``density_input[s, k] =
    inverse_density[index[s, k]] / max_k' inverse_density[index[s, k']]``: the same float
    operations as the torch code, so bit-identical.

    Args:
        xyz: ``(N, 3)`` contiguous float32 layer input coordinates.
        new_xyz: ``(S, 3)`` contiguous float32 centroids.
        index: ``(S, K)`` contiguous int64 indices into ``N`` (not checked, as in :func:`combine`).
        inverse_density: ``(N,)`` contiguous float32, > 0.
        relative: ``(S, K, 3)`` contiguous float32 result buffer.
        density_input: ``(S, K)`` contiguous float32 result buffer.
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    num_centroids, group_size = index.shape
    if (xyz.ndim != 2 or xyz.shape[1] != 3 or new_xyz.shape != (num_centroids, 3)
            or inverse_density.shape != (xyz.shape[0],) or relative.shape != (num_centroids, group_size, 3)
            or density_input.shape != (num_centroids, group_size) or group_size < 1):
        raise ValueError(f"group_geometry: inconsistent shapes xyz {tuple(xyz.shape)}, new_xyz "
                         f"{tuple(new_xyz.shape)}, index {tuple(index.shape)}, inverse_density "
                         f"{tuple(inverse_density.shape)}, relative {tuple(relative.shape)}, density_input "
                         f"{tuple(density_input.shape)}")
    status = library.group_geometry(
        _pointer(xyz, torch.float32, "xyz"), _pointer(new_xyz, torch.float32, "new_xyz"),
        _pointer(index, torch.int64, "index"), _pointer(inverse_density, torch.float32, "inverse_density"),
        num_centroids, group_size, _pointer(relative, torch.float32, "relative"),
        _pointer(density_input, torch.float32, "density_input"),
    )
    _check(status, "group_geometry")


def farthest_point_sample(points: torch.Tensor, k: int, start: int = 0,
                          out: torch.Tensor | None = None) -> torch.Tensor:
    """Farthest point sampling of one cloud, the same indices as the NumPy FPS loop.

    Same arithmetic and tie rule as ``_fps_batched_numpy`` in
    :mod:`defgoal_sys.ops.farthest_point_sample` (float32 squared distances without fused
    multiply-adds, the lowest index on ties, no index twice).

    Args:
        points: ``(N, 3)`` contiguous float32 coordinates, no NaN.
        k: Samples, ``1 <= k <= N``.
        start: Index of the first sample, ``0 <= start < N``.
        out: Optional contiguous ``(k,)`` int64 result buffer.

    Returns:
        ``(k,)`` int64 indices in sampling order.
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    if points.ndim != 2 or points.shape[1] != 3 or not 1 <= k <= points.shape[0] or not 0 <= start < points.shape[0]:
        raise ValueError(f"farthest_point_sample: expected (N, 3) points, 1 <= k <= N and 0 <= start < N, got "
                         f"{tuple(points.shape)}, k={k}, start={start}")
    if out is None:
        out = torch.empty(k, dtype=torch.int64)
    if out.shape != (k,):
        raise ValueError(f"farthest_point_sample: expected out ({k},), got {tuple(out.shape)}")
    padded = -(-points.shape[0] // MAX_WIDTH) * MAX_WIDTH
    work = torch.empty(4 * padded)
    status = library.farthest_point_sample(_pointer(points, torch.float32, "points"), points.shape[0], k, start,
                                           work.data_ptr(), _pointer(out, torch.int64, "out"))
    _check(status, "farthest_point_sample")
    return out


def sq_distances(centred: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Squared pairwise distances of one cloud, the float operations of the torch fast path.

    ``max(|a_i|^2 + |a_j|^2 - 2 a_i . a_j, 0)`` as
    :func:`defgoal_sys.ops.pairwise_sq_distances.pairwise_sq_distances` computes it on
    coordinates centred on their mean (the dot product as MKL's AVX-512 kernel rounds it:
    bit-identical there, within an ulp where the BLAS rounds differently).

    Args:
        centred: ``(N, 3)`` contiguous float32 coordinates minus their mean, no NaN.
        out: Optional contiguous ``(N, N)`` float32 result buffer.

    Returns:
        ``(N, N)`` squared distances (units of the coordinates, squared).
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    num_points = centred.shape[0]
    if centred.shape != (num_points, 3) or num_points < 1:
        raise ValueError(f"sq_distances: expected (N, 3) points with N >= 1, got {tuple(centred.shape)}")
    if out is None:
        out = torch.empty(num_points, num_points)
    if out.shape != (num_points, num_points):
        raise ValueError(f"sq_distances: expected out ({num_points}, {num_points}), got {tuple(out.shape)}")
    work = torch.empty(4 * (-(-num_points // MAX_WIDTH) * MAX_WIDTH))
    _check(library.sq_distances(_pointer(centred, torch.float32, "centred"), num_points, work.data_ptr(),
                                _pointer(out, torch.float32, "out")), "sq_distances")
    return out


# ---- Fused layer steps ----------------------------------------------------------------------


class _MlpArguments(ctypes.Structure):
    """``MlpArguments`` of the C file (one Linear -> GroupNorm(1) -> ReLU stack)."""

    _fields_ = [("depth", ctypes.c_int), ("widths", _INT_P), ("weights", _FLOAT_PP), ("biases", _FLOAT_PP),
                ("gammas", _FLOAT_PP), ("betas", _FLOAT_PP), ("eps", _DOUBLE_P)]


class _LayerParameters(ctypes.Structure):
    """``LayerParameters`` of the C file (every parameter a fused step reads)."""

    _fields_ = [("weight_net", _MlpArguments), ("density_net", _MlpArguments),
                ("density_out_weight", _FLOAT_P), ("density_out_bias", ctypes.c_float),
                ("channels", ctypes.c_int64), ("in_channels", ctypes.c_int64), ("first_weight", _FLOAT_P),
                ("first_bias", _FLOAT_P), ("xyz_weight", _FLOAT_P), ("first_gamma", _FLOAT_P),
                ("first_beta", _FLOAT_P), ("first_eps", ctypes.c_double), ("out_channels", ctypes.c_int64),
                ("aggregate_gamma", _FLOAT_P), ("aggregate_beta", _FLOAT_P), ("aggregate_eps", ctypes.c_double)]


class LayerParameters:
    """One PointConv layer's parameters in the block the fused kernels read.

    The weight and density nets, the density net's output Linear, the first Linear's
    relative-coordinate columns ``W_xyz (C1, 3)`` (stored transposed), the first GroupNorm and the aggregate
    block's GroupNorm, as float32 arrays: views of contiguous float32 parameters (in-place
    updates show at once), copies of the rest (listed in :attr:`copied`, with the density
    net's output bias, held by value). Built from the modules by the caller, which rebuilds
    it when a parameter is replaced or a copied one changes (see
    ``FastLayerInference._native_parameters``).

    Args:
        weight_net: The weight net's ``(linears, norms)`` (3 -> ... -> 16).
        density_net: The density net's hidden ``(linears, norms)`` (1 -> ... -> w).
        density_out: The density net's ``Linear(w, 1)``.
        first_linear: The layer's first Linear (its first three input columns multiply
            ``x_j - c``).
        first_norm: The first Linear's ``GroupNorm(1, C1)``.
        aggregate_norm: The aggregate block's ``GroupNorm(1, C_out)``.

    Raises:
        ValueError: On sizes the kernels do not support.
    """

    def __init__(self, weight_net: tuple[Sequence[torch.nn.Linear], Sequence[torch.nn.GroupNorm]],
                 density_net: tuple[Sequence[torch.nn.Linear], Sequence[torch.nn.GroupNorm]],
                 density_out: torch.nn.Linear, first_linear: torch.nn.Linear, first_norm: torch.nn.GroupNorm,
                 aggregate_norm: torch.nn.GroupNorm) -> None:
        self.weight_net = MlpParameters(*weight_net)
        self.density_net = MlpParameters(*density_net)
        if (self.weight_net.in_width, self.weight_net.out_width, self.density_net.in_width) != (3, WEIGHT_OUT, 1) or (
                density_out.in_features, density_out.out_features) != (self.density_net.out_width, 1):
            raise ValueError(f"LayerParameters: expected a 3 -> ... -> {WEIGHT_OUT} weight net and a 1 -> ... -> w "
                             f"density net with a Linear(w, 1) output, got {self.weight_net.in_width} -> "
                             f"{self.weight_net.out_width}, {self.density_net.in_width} -> "
                             f"{self.density_net.out_width} and Linear({density_out.in_features}, "
                             f"{density_out.out_features})")
        channels = first_linear.out_features
        if first_linear.in_features < 3 or first_norm.num_channels != channels or channels % LANES:
            raise ValueError(f"LayerParameters: expected a first Linear(>= 3, C1) with C1 a multiple of {LANES} and "
                             f"GroupNorm(1, C1), got Linear({first_linear.in_features}, {channels}) and GroupNorm "
                             f"of {first_norm.num_channels} channels")
        # Copied values (see MlpParameters.copied): the nets' copies, the density net's output
        # bias (held by value) and every non-view array below (the transposed weights).
        self.copied = [*self.weight_net.copied, *self.density_net.copied, density_out.bias]
        arrays = {name: _float_array(tensor, self.copied) for name, tensor in (
            ("density_out", density_out.weight.reshape(-1)), ("first_weight", first_linear.weight.t()),
            ("first_bias", first_linear.bias), ("xyz_weight", first_linear.weight[:, :3].t()),
            ("first_gamma", first_norm.weight), ("first_beta", first_norm.bias),
            ("aggregate_gamma", aggregate_norm.weight), ("aggregate_beta", aggregate_norm.bias))}
        self._arrays = arrays  # keeps the buffers alive
        self.channels = channels
        self.in_channels = first_linear.in_features
        self.out_channels = aggregate_norm.num_channels

        def pointer(name: str) -> ctypes._Pointer:
            return arrays[name].ctypes.data_as(_FLOAT_P)

        self._struct = _LayerParameters(
            _MlpArguments(*self.weight_net.arguments()), _MlpArguments(*self.density_net.arguments()),
            pointer("density_out"), float(density_out.bias.detach()), channels, first_linear.in_features,
            pointer("first_weight"), pointer("first_bias"), pointer("xyz_weight"),
            pointer("first_gamma"), pointer("first_beta"), float(first_norm.eps), self.out_channels,
            pointer("aggregate_gamma"), pointer("aggregate_beta"), float(aggregate_norm.eps))
        self.address = ctypes.addressof(self._struct)


def grouping_work_size(num_points: int) -> int:
    """32-bit words of :func:`layer_grouping`'s work space for ``num_points`` input points."""
    padded = -(-num_points // MAX_WIDTH) * MAX_WIDTH
    return max(4 * padded, 2 * (num_points + LANES))


def layer_grouping(sq_distances: torch.Tensor, xyz: torch.Tensor, npoint: int, k: int, bandwidth: float,
                   centroid_rows: torch.Tensor | None = None, next_sq: torch.Tensor | None = None,
                   ) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A kNN layer's whole grouping of one cloud in one call.

    The same results as :func:`inverse_density`, :func:`farthest_point_sample` (when
    ``npoint < N``), the centroid rows' gathers, :func:`knn_select` and :func:`group_geometry`
    called in turn (bit for bit).

    Args:
        sq_distances: ``(N, N)`` contiguous float32 squared distances of ``xyz``, no NaN.
        xyz: ``(N, 3)`` contiguous float32 coordinates.
        npoint: Centroids ``S``, ``1 <= S <= N`` (``S = N``: every point in order).
        k: Neighbours per centroid, ``1 <= k <= N``.
        bandwidth: The density kernel's bandwidth ``h`` (units of ``xyz``), > 0.
        centroid_rows: ``(S, N)`` contiguous float32 buffer for the centroids' distance rows
            (needed when ``S < N``).
        next_sq: ``(S, S)`` contiguous float32 buffer for the centroids' own squared
            distances (needed when ``S < N``; with ``S = N`` they are ``sq_distances``).

    Returns:
        ``centroid_index (S,)`` int64 or ``None`` when ``S = N``, ``new_xyz (S, 3)``
        (``xyz`` itself when ``S = N``), ``neighbour_index (S, k)`` int64, ``relative
        (S, k, 3)`` and ``density_input (S, k)``, in new tensors.
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    num_points = xyz.shape[0]
    sampled = npoint < num_points
    if (xyz.shape != (num_points, 3) or sq_distances.shape != (num_points, num_points) or not 1 <= npoint <= num_points
            or not 1 <= k <= num_points or not bandwidth > 0 or sampled and (
                centroid_rows is None or next_sq is None or centroid_rows.shape != (npoint, num_points)
                or next_sq.shape != (npoint, npoint))):
        raise ValueError(f"layer_grouping: expected (N, N) distances, (N, 3) points, 1 <= npoint, k <= N, a bandwidth "
                         f"> 0 and (S, N), (S, S) buffers when S < N, got {tuple(sq_distances.shape)}, "
                         f"{tuple(xyz.shape)}, npoint={npoint}, k={k}, bandwidth={bandwidth}")
    inverse = torch.empty(num_points)
    work = torch.empty(grouping_work_size(num_points), dtype=torch.int32)
    neighbour_index = torch.empty(npoint, k, dtype=torch.int64)
    relative = torch.empty(npoint, k, 3)
    density_input = torch.empty(npoint, k)
    if sampled:
        centroid_index = torch.empty(npoint, dtype=torch.int64)
        new_xyz = torch.empty(npoint, 3)
        sampled_pointers = (centroid_index.data_ptr(), new_xyz.data_ptr(),
                            _pointer(centroid_rows, torch.float32, "centroid_rows"),
                            _pointer(next_sq, torch.float32, "next_sq"))
    else:
        centroid_index, new_xyz = None, xyz
        sampled_pointers = (None, None, None, None)
    status = library.layer_grouping(
        _pointer(sq_distances, torch.float32, "sq_distances"), _pointer(xyz, torch.float32, "xyz"), num_points,
        npoint, k, -0.5 / (bandwidth * bandwidth), work.data_ptr(), inverse.data_ptr(), *sampled_pointers,
        neighbour_index.data_ptr(), relative.data_ptr(), density_input.data_ptr())
    _check(status, "layer_grouping")
    return centroid_index, new_xyz, neighbour_index, relative, density_input


def group_all_grouping(sq_distances: torch.Tensor, xyz: torch.Tensor, bandwidth: float,
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The group-all layer's grouping of one cloud: its mean, relative coordinates and densities.

    Args:
        sq_distances: ``(N, N)`` contiguous float32 squared distances of ``xyz``, no NaN.
        xyz: ``(N, 3)`` contiguous float32 coordinates.
        bandwidth: The density kernel's bandwidth ``h``, > 0.

    Returns:
        ``new_xyz (1, 3)`` (the mean, float64 sums), ``relative (N, 3)`` and
        ``density_input (N,)`` (inverse densities over their largest), in new tensors.
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    num_points = xyz.shape[0]
    if xyz.shape != (num_points, 3) or sq_distances.shape != (num_points, num_points) or num_points < 1 or not (
            bandwidth > 0):
        raise ValueError(f"group_all_grouping: expected (N, N) distances, (N, 3) points and a bandwidth > 0, got "
                         f"{tuple(sq_distances.shape)}, {tuple(xyz.shape)} and {bandwidth}")
    inverse = torch.empty(num_points)
    new_xyz = torch.empty(1, 3)
    relative = torch.empty(num_points, 3)
    density_input = torch.empty(num_points)
    status = library.group_all_grouping(
        _pointer(sq_distances, torch.float32, "sq_distances"), _pointer(xyz, torch.float32, "xyz"), num_points,
        -0.5 / (bandwidth * bandwidth), inverse.data_ptr(), new_xyz.data_ptr(), relative.data_ptr(),
        density_input.data_ptr())
    _check(status, "group_all_grouping")
    return new_xyz, relative, density_input


def _shapes(**tensors: torch.Tensor) -> str:
    """``name (shape)`` of every tensor, for the fused wrappers' error messages."""
    return ", ".join(f"{name} {tuple(tensor.shape)}" for name, tensor in tensors.items())


def layer_features(parameters: LayerParameters, point_input: torch.Tensor, new_xyz: torch.Tensor,
                   index: torch.Tensor, relative: torch.Tensor, density: torch.Tensor, points: torch.Tensor,
                   work: torch.Tensor, centre_work: torch.Tensor, weights: torch.Tensor,
                   out: torch.Tensor) -> torch.Tensor:
    """A kNN layer's combined features of one cloud in one call (before the aggregate Linear).

    The first Linear per input point, ``P = W [x_j, f_j] + b``, then
    :func:`neighbour_weights`, the centroid terms ``Q = c W_xyz^T``, the first GroupNorm's
    statistics of ``P[index] - Q`` (in closed form) folded into a scale of ``P`` and a shift
    per centroid, then :func:`combine`.

    Args:
        parameters: The layer's :class:`LayerParameters`.
        point_input: ``(N, 3 + C_in)`` contiguous float32 coordinates and features.
        new_xyz: ``(S, 3)`` contiguous float32 centroids.
        index: ``(S, K)`` contiguous int64 neighbour indices into ``N`` (checked: an index
            outside raises :class:`NativeKernelError`).
        relative: ``(S K, 3)`` contiguous float32 neighbour-minus-centroid coordinates.
        density: ``(S K,)`` contiguous float32 normalised inverse densities.
        points: ``(N, C1)`` contiguous float32 work buffer (``P``, then scaled).
        work: Float32 work space of at least ``neighbour_weights_work_size(S K)`` entries
            (contents undefined; it may share memory with ``out``).
        centre_work: Float32 work space of at least ``2 S C1`` entries.
        weights: ``(S K, 16)`` contiguous float32 buffer for the neighbour weights.
        out: ``(S, 16, C1)`` contiguous float32 result buffer.

    Returns:
        ``out``: ``sum_k weights * relu(GroupNorm(P[index] - Q))`` per centroid.
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    num_centroids, group_size = index.shape
    num_points = point_input.shape[0]
    length = num_centroids * group_size
    channels = parameters.channels
    if (point_input.shape != (num_points, parameters.in_channels) or points.shape != (num_points, channels)
            or new_xyz.shape != (num_centroids, 3) or relative.shape != (length, 3) or density.shape != (length,)
            or length % LANES or weights.shape != (length, WEIGHT_OUT)
            or out.shape != (num_centroids, WEIGHT_OUT, channels) or work.numel() < neighbour_weights_work_size(length)
            or centre_work.numel() < 2 * num_centroids * channels):
        shapes = _shapes(point_input=point_input, points=points, new_xyz=new_xyz, index=index, relative=relative,
                         density=density, weights=weights, out=out, work=work, centre_work=centre_work)
        raise ValueError(f"layer_features: inconsistent shapes (3 + C_in = {parameters.in_channels}, C1 = "
                         f"{channels}): {shapes}")
    status = library.layer_features(
        parameters.address, _pointer(point_input, torch.float32, "point_input"),
        _pointer(points, torch.float32, "points"),
        num_points, _pointer(new_xyz, torch.float32, "new_xyz"), _pointer(index, torch.int64, "index"), num_centroids,
        group_size, _pointer(relative, torch.float32, "relative"), _pointer(density, torch.float32, "density"),
        _pointer(work, torch.float32, "work"), _pointer(centre_work, torch.float32, "centre_work"),
        _pointer(weights, torch.float32, "weights"), _pointer(out, torch.float32, "out"))
    _check(status, "layer_features")
    return out


def group_all_features(parameters: LayerParameters, point_input: torch.Tensor, new_xyz: torch.Tensor,
                       relative: torch.Tensor, density: torch.Tensor, points: torch.Tensor, work: torch.Tensor,
                       weights: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """The group-all layer's combined features of one cloud in one call.

    Args:
        parameters: The layer's :class:`LayerParameters`.
        point_input: ``(N, 3 + C_in)`` contiguous float32 coordinates and features.
        new_xyz: ``(1, 3)`` contiguous float32 centroid (the points' mean).
        relative: ``(N, 3)`` contiguous float32 coordinates relative to it.
        density: ``(N,)`` contiguous float32 normalised inverse densities.
        points: ``(N, C1)`` contiguous float32 work buffer: ``P = W [x_j, f_j] + b``, then
            ``relu(GroupNorm(P - W_xyz c))``.
        work: Float32 work space of at least ``neighbour_weights_work_size(N)`` entries.
        weights: ``(N, 16)`` contiguous float32 buffer for the neighbour weights.
        out: ``(16, C1)`` contiguous float32 result buffer.

    Returns:
        ``out = weights^T relu(GroupNorm(P - W_xyz c))``.
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    num_points = relative.shape[0]
    channels = parameters.channels
    if (point_input.shape != (num_points, parameters.in_channels) or points.shape != (num_points, channels)
            or new_xyz.shape != (1, 3) or relative.shape != (num_points, 3) or density.shape != (num_points,)
            or num_points % LANES or weights.shape != (num_points, WEIGHT_OUT) or out.shape != (WEIGHT_OUT, channels)
            or work.numel() < neighbour_weights_work_size(num_points)):
        shapes = _shapes(point_input=point_input, points=points, new_xyz=new_xyz, relative=relative, density=density,
                         weights=weights, out=out, work=work)
        raise ValueError(f"group_all_features: inconsistent shapes (3 + C_in = {parameters.in_channels}, C1 = "
                         f"{channels}): {shapes}")
    status = library.group_all_features(
        parameters.address, _pointer(point_input, torch.float32, "point_input"),
        _pointer(points, torch.float32, "points"),
        num_points, _pointer(new_xyz, torch.float32, "new_xyz"), _pointer(relative, torch.float32, "relative"),
        _pointer(density, torch.float32, "density"), _pointer(work, torch.float32, "work"),
        _pointer(weights, torch.float32, "weights"), _pointer(out, torch.float32, "out"))
    _check(status, "group_all_features")
    return out


def aggregate_norm_relu(parameters: LayerParameters, values: torch.Tensor) -> torch.Tensor:
    """The aggregate block's ``GroupNorm(1, C_out)`` and ReLU, in place.

    Args:
        parameters: The layer's :class:`LayerParameters`.
        values: ``(R, C_out)`` contiguous float32 aggregate Linear outputs of one cloud.

    Returns:
        ``values``, normalised over all ``R C_out`` entries and rectified.
    """
    library = _library()
    if library is None:
        raise NativeKernelError("compiled kernels unavailable")
    if values.ndim != 2 or values.shape[1] != parameters.out_channels or values.shape[0] < 1:
        raise ValueError(f"aggregate_norm_relu: expected (R, {parameters.out_channels}) values, got "
                         f"{tuple(values.shape)}")
    _check(library.aggregate_norm_relu(parameters.address, _pointer(values, torch.float32, "values"),
                                       values.shape[0]), "aggregate_norm_relu")
    return values
