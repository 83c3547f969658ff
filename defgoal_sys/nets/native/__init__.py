"""Compiled PointConv inner loops as torch operators, built at install time.

The inference fast path of :mod:`defgoal_sys.nets.pointconv` calls six fused entry points
when they are available, and its torch/NumPy implementation otherwise. Per cloud, each
runs one layer step in one operator call:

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
:func:`group_statistics`, the direct form of the first GroupNorm's sums, is not on the
path: the closed form costs less):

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

Code: the numerical kernels are plain C (``pointconv_kernels.c``, declared in
``pointconv_kernels.h``); ``pointconv_ops.cpp`` registers them as the operators
``torch.ops.defgoal_native.<name>`` (``TORCH_LIBRARY``), which take typed tensors, check
dtype (float32 / int64), device (CPU), contiguity and shapes (a ``ValueError`` naming the
argument, expected and got) and call the kernels. The functions here allocate the outputs
a caller does not pass and turn a kernel's own rejection into :class:`NativeKernelError`.

Build: at install time (``scripts/setup.sh`` runs ``python -m defgoal_sys.nets.native``)
the C file is compiled with the system C compiler (``$CC``, else ``cc``) once per fixed ISA
level of :data:`VARIANTS` (``-O3 -march=x86-64-v4 -mprefer-vector-width=512`` and
``-O3 -march=x86-64-v3``, never ``-march=native``), so the code, and the float results, do
not depend on the host that built it; the binding is compiled once (``$CXX``, else ``c++``,
baseline x86-64) against torch's headers and libraries with the flags of
:mod:`torch.utils.cpp_extension` (its include and library paths, C++20, torch's C++ ABI)
and linked with each variant into one shared library. The compiles run concurrently. The
libraries go to a cache directory (``$DEFGOAL_SYS_NATIVE_CACHE``, else
``$XDG_CACHE_HOME/defgoal_sys/native``, else ``~/.cache/defgoal_sys/native``), named by
variant and by a digest of the sources, the flags and the torch build; each is written to
a temporary name and renamed, so concurrent processes never load a half-written file. At
run time the loader picks the best variant the CPU supports (:func:`cpu_variant`, from
``/proc/cpuinfo``) and only loads it (``torch.ops.load_library``): nothing is compiled or
downloaded then. A process that finds no built library for its CPU (or a CPU below
x86-64-v3) logs one warning and keeps the torch path. ``DEFGOAL_SYS_NATIVE=0`` turns the
kernels off; ``DEFGOAL_SYS_NATIVE_LANES=8|16`` forces the C code's vector width in the
libraries built and loaded (the tests build the 16-lane code on AVX2 CPUs too).

The kernels take one cloud; callers (the fast path) have validated values (no NaN)
already. They compute what the torch path computes, to float rounding:
``tests/nets/test_native_kernels.py`` compares them with it.
"""

from __future__ import annotations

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

import torch

LOGGER = logging.getLogger(__name__)

HERE = Path(__file__).parent
SOURCE = HERE / "pointconv_kernels.c"
HEADER = HERE / "pointconv_kernels.h"
BINDING = HERE / "pointconv_ops.cpp"
COMMON_FLAGS = ("-O3", "-fPIC")
# The binding is glue (checks and one call per operator): baseline x86-64, no ISA flags.
BINDING_FLAGS = ("-O2", "-fPIC", "-std=c++20")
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
# Sizes the C code supports (see pointconv_kernels.h). LANES is the multiple the callers
# guarantee; the C code works in 16 lanes with AVX-512 and in 8 otherwise.
MAX_WIDTH = 16
LANES = 16
WEIGHT_OUT = 16


class NativeKernelError(RuntimeError):
    """The compiled kernels could not be built or loaded, or a kernel rejected its sizes."""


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
    """The C compiler flags of ``variant`` (the kernels' object), plus the forced lane count if one is set."""
    lanes = _forced_lanes()
    flags = (*COMMON_FLAGS, *VARIANTS[variant][0])
    return flags if lanes is None else (*flags, f"-DPOINTCONV_LANES={lanes}")


def cache_dir() -> Path:
    """Directory that holds the built libraries."""
    if os.environ.get(CACHE_VARIABLE):
        return Path(os.environ[CACHE_VARIABLE])
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "defgoal_sys" / "native"


def _torch_build() -> str:
    """The torch build the binding is compiled and linked against (version, C++ ABI, place)."""
    return f"torch {torch.__version__} cxx11abi={int(torch._C._GLIBCXX_USE_CXX11_ABI)} {Path(torch.__file__).parent}"


def library_path(variant: str) -> Path:
    """Where the library of ``variant`` built from these sources lives in :func:`cache_dir`."""
    digest = hashlib.sha256()
    flags = " ".join((*variant_flags(variant), "|", *BINDING_FLAGS))
    for part in (*(path.read_bytes() for path in (SOURCE, HEADER, BINDING)), flags.encode(), _torch_build().encode()):
        digest.update(part)
        digest.update(b"\0")
    return cache_dir() / f"pointconv_kernels_{variant}_{digest.hexdigest()[:16]}.so"


def _compiler(variable: str, default: str) -> str:
    """The compiler ``$variable`` names (else ``default``), resolved on ``PATH``."""
    name = os.environ.get(variable) or default
    path = shutil.which(name)
    if path is None:
        raise NativeKernelError(f"no compiler found (tried ${variable} or {default!r} on PATH: {name!r}) to build "
                                f"the compiled PointConv kernels")
    return path


def build(force: bool = False) -> list[Path]:
    """Builds every variant into the cache (those not there yet); returns their paths.

    Run at install time (``scripts/setup.sh``, ``python -m defgoal_sys.nets.native``);
    the loader never compiles.

    Args:
        force: Rebuild even where the cached library exists.

    Raises:
        NativeKernelError: Not an x86-64 machine, no C or C++ compiler, or a compiler or the
            linker failed (its output is included).
    """
    if not _is_x86_64():
        raise NativeKernelError(f"the kernels are built for x86-64 only, not {platform.machine()}")
    compilers = _compiler("CC", "cc"), _compiler("CXX", "c++")
    targets = {variant: library_path(variant) for variant in VARIANTS}
    missing = {variant: target for variant, target in targets.items() if force or not target.exists()}
    if missing:
        _build_libraries(*compilers, missing)
    return list(targets.values())


def _build_libraries(c_compiler: str, cxx_compiler: str, targets: dict[str, Path]) -> None:
    """Compiles the binding once and the C file per variant (concurrently), links each
    variant's library in a scratch directory of :func:`cache_dir` and renames it into place."""
    from torch.utils import cpp_extension  # build time only: it imports setuptools

    directory = cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=directory) as scratch_name:
        scratch = Path(scratch_name)
        binding = scratch / "pointconv_ops.o"
        abi = f"-D_GLIBCXX_USE_CXX11_ABI={int(torch._C._GLIBCXX_USE_CXX11_ABI)}"
        includes = [f"-I{path}" for path in cpp_extension.include_paths()]
        compiles = {BINDING.name: [cxx_compiler, *BINDING_FLAGS, abi, *includes, "-c", str(BINDING),
                                   "-o", str(binding)]}
        for variant in targets:
            compiles[f"{SOURCE.name} ({variant})"] = [c_compiler, *variant_flags(variant), "-c", str(SOURCE), "-o",
                                                     str(scratch / f"kernels_{variant}.o")]
        _run_concurrently(compiles, scratch)
        library_dirs = cpp_extension.library_paths()
        link_flags = [*(f"-L{path}" for path in library_dirs), *(f"-Wl,-rpath,{path}" for path in library_dirs),
                      "-lc10", "-ltorch_cpu", "-lm"]
        _run_concurrently({target.name: [cxx_compiler, "-shared", "-o", str(scratch / target.name),
                                         str(scratch / f"kernels_{variant}.o"), str(binding), *link_flags]
                           for variant, target in targets.items()}, scratch)
        for target in targets.values():
            os.replace(scratch / target.name, target)
            LOGGER.info("built %s", target)


def _run_concurrently(commands: dict[str, list[str]], scratch: Path) -> None:
    """Runs every ``{label: command}`` at once (output to files in ``scratch``), waits for all.

    Raises:
        NativeKernelError: A command failed: the first (in order) with its exit status and output.
    """
    running = []
    for number, (label, command) in enumerate(commands.items()):
        log = scratch / f"step{number}.log"
        with log.open("w") as output:
            process = subprocess.Popen(command, stdout=output, stderr=subprocess.STDOUT)
        running.append((label, command, log, process))
    finished = [(label, command, log, process.wait()) for label, command, log, process in running]
    for label, command, log, status in finished:
        if status != 0:
            raise NativeKernelError(f"building {label} failed ({command[0]}, exit {status}):\n"
                                    f"{log.read_text().strip()}")


@functools.cache
def _library() -> object | None:
    """The loaded operators (``torch.ops.defgoal_native``), or ``None`` when disabled or not
    built (logged once)."""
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
        torch.ops.load_library(str(path))
    except (OSError, RuntimeError) as error:
        LOGGER.warning("compiled PointConv kernels unavailable, using the torch path: %s", error)
        return None
    return torch.ops.defgoal_native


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
        ``{"cpu_model": str, "vector_isa": "avx512" | "avx2" | "other", "native_lanes": 16 | 8,
        "kernel_variant": str | None}`` (``native_lanes`` is what the C code compiles to in the
        variant this CPU loads, :func:`cpu_variant`, or what ``$DEFGOAL_SYS_NATIVE_LANES`` forces).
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


def _call(name: str, *arguments: object) -> object:
    """Runs operator ``name`` of the loaded library.

    Raises:
        NativeKernelError: The kernels are not loaded, or the kernel rejected its sizes.
        ValueError: The operator's checks rejected an argument (dtype, device, contiguity or shape).
    """
    library = _library()
    if library is None:
        raise NativeKernelError(f"{name}: compiled kernels unavailable")
    try:
        return getattr(library, name)(*arguments)
    except RuntimeError as error:
        raise NativeKernelError(str(error)) from error


def knn_select(rows: torch.Tensor, k: int, out: torch.Tensor | None = None) -> torch.Tensor:
    """Indices of the ``k`` smallest entries of every row, ties broken by the lower index.

    Args:
        rows: ``(S, N)`` contiguous float32 values (e.g. squared distances), no NaN.
        k: ``1 <= k <= N``.
        out: Optional contiguous ``(S, k)`` int64 result buffer.

    Returns:
        ``(S, k)`` int64 indices into ``N``, in no set order within a row.
    """
    if out is None:
        out = torch.empty(rows.shape[0], max(k, 0), dtype=torch.int64)
    _call("knn_select", rows, k, out)
    return out


def _float_tensor(tensor: torch.Tensor, copied: list[torch.Tensor]) -> torch.Tensor:
    """``tensor`` as a contiguous float32 CPU tensor: itself, detached (its memory, so in-place
    updates show), where it is one already, else a copy (``tensor`` is then appended to ``copied``)."""
    value = tensor.detach()
    if value.dtype != torch.float32 or value.device.type != "cpu" or not value.is_contiguous():
        value = value.to("cpu", torch.float32).contiguous()
        copied.append(tensor)
    return value


class MlpParameters:
    """A Linear -> GroupNorm(1) -> ReLU stack's parameters as the operators take them.

    :attr:`tensors` lists ``weight, bias, gamma, beta`` per block (float32, views of the
    module's memory where it is contiguous float32 already), :attr:`eps` each block's
    GroupNorm eps. Rebuilt by the caller when the parameters change (see :func:`mlp_parameters`).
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
        # The tensors whose values this block holds as copies (not views of their memory):
        # a caller that caches the block must rebuild it when one of them changes in place.
        self.copied: list[torch.Tensor] = []
        self.tensors = [_float_tensor(tensor, self.copied) for linear, norm in zip(linears, norms, strict=True)
                        for tensor in (linear.weight, linear.bias, norm.weight, norm.bias)]
        self.eps = [float(norm.eps) for norm in norms]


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
    length = relative.shape[0]
    if out is None:
        out = torch.empty(length, WEIGHT_OUT)
    if work is None:
        work = torch.empty(neighbour_weights_work_size(length))
    out_weight, out_bias = density_out
    _call("neighbour_weights", relative, density, weight_net.tensors, weight_net.eps, density_net.tensors,
          density_net.eps, out_weight, float(out_bias), work, out)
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
    _call("combine", points, shift, index, weights, out)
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
    total, total_sq = _call("group_statistics", points, offsets, index)
    return float(total), float(total_sq)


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
    if out is None:
        out = torch.empty(sq_distances.shape[0] if sq_distances.ndim else 0)
    _call("inverse_density", sq_distances, float(bandwidth), out)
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
    _call("group_geometry", xyz, new_xyz, index, inverse_density, relative, density_input)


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
    if out is None:
        out = torch.empty(max(k, 0), dtype=torch.int64)
    _call("farthest_point_sample", points, k, start, out)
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
    if out is None:
        num_points = centred.shape[0] if centred.ndim else 0
        out = torch.empty(num_points, num_points)
    _call("sq_distances", centred, out)
    return out


# ---- Fused layer steps ----------------------------------------------------------------------


class LayerParameters:
    """One PointConv layer's parameters in the block the fused operators take.

    The weight and density nets, the density net's output Linear, the first Linear's
    weight and its relative-coordinate columns ``W_xyz (C1, 3)`` (both stored transposed),
    the first GroupNorm and the aggregate block's GroupNorm, as float32 tensors: views of
    contiguous float32 parameters (in-place updates show at once), copies of the rest
    (listed in :attr:`copied`, with the density net's output bias, held by value). Built from
    the modules by the caller, which rebuilds it when a parameter is replaced or a copied one
    changes (see ``FastLayerInference._native_parameters``).

    :attr:`tensors`, :attr:`scalars` and :attr:`weight_net_depth` are the operators' layer
    block (its layout is described in ``pointconv_ops.cpp``).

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
        # bias (held by value) and every tensor copied below (the transposed weights).
        self.copied = [*self.weight_net.copied, *self.density_net.copied, density_out.bias]
        layer = [_float_tensor(tensor, self.copied) for tensor in (
            density_out.weight, first_linear.weight.t(), first_linear.bias, first_linear.weight[:, :3].t(),
            first_norm.weight, first_norm.bias, aggregate_norm.weight, aggregate_norm.bias)]
        self.tensors = [*self.weight_net.tensors, *self.density_net.tensors, *layer]
        self.scalars = [*self.weight_net.eps, *self.density_net.eps, float(density_out.bias.detach()),
                        float(first_norm.eps), float(aggregate_norm.eps)]
        self.weight_net_depth = len(self.weight_net.eps)
        self.aggregate = (layer[6], layer[7], float(aggregate_norm.eps))
        self.channels = channels
        self.in_channels = first_linear.in_features
        self.out_channels = aggregate_norm.num_channels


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
    sizes = max(npoint, 0), max(k, 0)
    neighbour_index = torch.empty(sizes, dtype=torch.int64)
    relative = torch.empty(*sizes, 3)
    density_input = torch.empty(sizes)
    if npoint < xyz.shape[0]:
        centroid_index, new_xyz = torch.empty(sizes[0], dtype=torch.int64), torch.empty(sizes[0], 3)
    else:
        centroid_index, new_xyz = None, xyz
    _call("layer_grouping", sq_distances, xyz, npoint, k, float(bandwidth),
          centroid_index, None if centroid_index is None else new_xyz, centroid_rows, next_sq,
          neighbour_index, relative, density_input)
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
    num_points = xyz.shape[0]
    new_xyz, relative, density_input = torch.empty(1, 3), torch.empty(num_points, 3), torch.empty(num_points)
    _call("group_all_grouping", sq_distances, xyz, float(bandwidth), new_xyz, relative, density_input)
    return new_xyz, relative, density_input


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
    _call("layer_features", parameters.tensors, parameters.scalars, parameters.weight_net_depth, point_input, new_xyz,
          index, relative, density, points, work, centre_work, weights, out)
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
    _call("group_all_features", parameters.tensors, parameters.scalars, parameters.weight_net_depth, point_input,
          new_xyz, relative, density, points, work, weights, out)
    return out


def aggregate_norm_relu(parameters: LayerParameters, values: torch.Tensor) -> torch.Tensor:
    """The aggregate block's ``GroupNorm(1, C_out)`` and ReLU, in place.

    Args:
        parameters: The layer's :class:`LayerParameters`.
        values: ``(R, C_out)`` contiguous float32 aggregate Linear outputs of one cloud.

    Returns:
        ``values``, normalised over all ``R C_out`` entries and rectified.
    """
    _call("aggregate_norm_relu", *parameters.aggregate, values)
    return values
