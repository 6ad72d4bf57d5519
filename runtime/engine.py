"""onnxruntime sessions for a bundle's memory: its read, write, step and apply-write graphs.

The encoder session is in ``runtime/inference.py`` (``FeatureExtractor``); this module also
holds what both share: the execution providers and the session options.

The write graphs return only the cubes they changed - on video one to a few of the N - so a
frame never copies or rewrites the whole memory on the host. Where the memory state lives
between frames is its residency (``RESIDENCIES``, ``MemoryEngine(resident=...)``):

- ``host`` (the default on the CPU and OpenVINO providers): host arrays the graphs read through
  OrtValues bound to them (no copy per frame); the engine puts a write's cubes back in place
  (``ResidentMemory.apply_write``). On a CUDA or TensorRT provider onnxruntime would copy the
  memory to the device for each graph run.
- ``device`` (the default on CUDA and TensorRT): OrtValues onnxruntime owns on the first
  provider's device (CUDA memory; plain CPU memory on the CPU provider, which is how the path is
  tested without a GPU), two per state array. The write's outputs stay on the device: the new
  norms and usage go straight into the spare buffers, and the bundle's ``apply_write`` graph
  (format 6) scatters the written cubes into the spare spectrum (and cells); then the buffers
  swap. Only what the loop reads (score, score map, the per-cube vectors) is bound to the host;
  the memory comes to the host only when ``state()`` is asked for (checkpoints, exit). A bundle
  of format 5 has no ``apply_write`` graph: its memory stays on the host (said in one line).

The canonical spatial state is produced only when asked for, in either residency.

Each memory graph comes in two DFT lowerings (``vismem.runtime.bundle.DFT_LOWERINGS``): ``op``
(the ONNX DFT operator, float64 similarities) and ``matmul`` (constant DFT matrices, float32 end
to end). ``resolve_lowering`` picks ``op`` on the CPU execution provider and ``matmul`` on every
other, which has no DFT kernel (CUDA, TensorRT) or no float64 (OpenVINO).

The reading and writing rates (bundle format 2): inputs of the graphs that start at the
manifest's values and can be changed between frames (``MemoryEngine.reading_rate`` /
``writing_rate``, e.g. by a MAVLink PARAM_SET) without reloading anything.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import onnxruntime as ort

from vismem.core.errors import BundleError, VismemError
from vismem.runtime.bundle import (
    APPLY_WRITE,
    DFT_LOWERINGS,
    MEMORY_GRAPHS,
    RATE_SHAPES,
    Bundle,
    graph_name,
    shape_text,
)
from vismem.runtime.state import MemoryState, ResidentMemory, from_resident, to_resident

log = logging.getLogger(__name__)

#: Names a user may give for execution providers, and what onnxruntime calls them.
PROVIDER_ALIASES = {
    "cpu": "CPUExecutionProvider",
    "cuda": "CUDAExecutionProvider",
    "tensorrt": "TensorrtExecutionProvider",
    "openvino": "OpenVINOExecutionProvider",
}
#: Options each provider is created with (OpenVINO on the companion computer's CPU, in float32).
PROVIDER_OPTIONS = {"OpenVINOExecutionProvider": {"device_type": "CPU"}}
#: The TensorRT option that builds the encoder's engine in FP16 (``FeatureExtractor(fp16=True)``).
FP16_OPTIONS = {"TensorrtExecutionProvider": {"trt_fp16_enable": True}}
#: The onnxruntime device name of each provider whose memory is not the host's (OrtValue device names).
PROVIDER_DEVICES = {"CUDAExecutionProvider": "cuda", "TensorrtExecutionProvider": "cuda"}
#: Where the memory state lives between frames (``MemoryEngine(resident=...)``, module docstring).
RESIDENCIES = ("host", "device")
#: ``--dft`` choices: a lowering, or ``auto`` (``resolve_lowering``).
DFT_CHOICES = (*DFT_LOWERINGS, "auto")


def resolve_lowering(dft: str | None, providers: list[str]) -> str:
    """The memory graphs' DFT lowering: as asked, or for ``auto`` (the default) the DFT-op graphs on
    the CPU execution provider and the matmul graphs on any other first provider."""
    dft = dft or "auto"
    if dft not in DFT_CHOICES:
        raise VismemError(f"unknown DFT lowering {dft!r}; choose from {', '.join(DFT_CHOICES)}")
    if dft != "auto":
        return dft
    return "op" if providers[0] == "CPUExecutionProvider" else "matmul"


def resolve_providers(requested: list[str] | None) -> list[str]:
    """Execution providers to use, in priority order, always ending with CPU.

    A provider that is asked for but not present in this onnxruntime build is skipped with a
    warning (a Jetson build has CUDA/TensorRT, a Pi build has only CPU).
    """
    available = ort.get_available_providers()
    chosen: list[str] = []
    for name in requested or ["cpu"]:
        provider = PROVIDER_ALIASES.get(name.lower(), name)
        if provider not in PROVIDER_ALIASES.values():
            raise VismemError(
                f"unknown execution provider {name!r}; choose from {', '.join(PROVIDER_ALIASES)}"
            )
        if provider not in available:
            log.warning(
                "execution provider %s is not available in this onnxruntime (has %s); skipped",
                provider,
                available,
            )
            continue
        if provider not in chosen:
            chosen.append(provider)
    if "CPUExecutionProvider" not in chosen:
        chosen.append("CPUExecutionProvider")
    return chosen


_global_threads: int | None = None
_global_pool_allowed = False


def allow_global_thread_pool() -> None:
    """Let this process's sessions share one onnxruntime thread pool (for processes vismem owns).

    The encoder and memory sessions run one after another every frame; with a pool each,
    idle threads of one session spin while the next runs and steal its cores (measured on 2
    cores: encoder 21.7 -> 5.6 ms, read 10.3 -> 2.7 ms, write 11.3 -> 3.1 ms; per-session pools
    without spinning: 8.4, 3.2, 3.9 ms). onnxruntime's global pool is process-wide and makes
    every later session in the process require it, so only the ``vismem`` command turns it on;
    library users keep ordinary per-session pools.
    """
    global _global_pool_allowed
    _global_pool_allowed = True


def _use_global_pool(threads: int | None) -> bool:
    global _global_threads
    if not _global_pool_allowed or not hasattr(ort, "set_global_thread_pool_sizes"):
        return False  # onnxruntime < 1.24 has no process-wide pool in Python: per-session pools
    wanted = int(threads or 0)
    if _global_threads is None:
        ort.set_global_thread_pool_sizes(wanted, 1)
        _global_threads = wanted
    elif wanted != _global_threads:
        log.warning(
            "onnxruntime thread pool already has %s threads; ignoring --threads %s",
            _global_threads or "default",
            wanted,
        )
    return True


def session_options(threads: int | None) -> ort.SessionOptions:
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.log_severity_level = 3
    # Sharp writing/reading vectors put most weights far below float32's normal range;
    # denormal arithmetic is ~100x slower on x86. Flushing them to zero changes no result
    # beyond 1e-38 (measured: the online loop's read+write went from 2x slower to nominal).
    options.add_session_config_entry("session.set_denormal_as_zero", "1")
    if _use_global_pool(threads):
        options.use_per_session_threads = False
    else:
        if threads:
            options.intra_op_num_threads = int(threads)
        options.inter_op_num_threads = 1
        # Sessions take turns every frame: a pool spinning for work steals the next one's cores.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


def _with_options(providers: list[str], extra: dict[str, dict] | None = None) -> list:
    """Providers with their options: ``PROVIDER_OPTIONS`` and, on top, ``extra`` (e.g. ``FP16_OPTIONS``)."""
    extra = extra or {}
    chosen = []
    for name in providers:
        options = {**PROVIDER_OPTIONS.get(name, {}), **extra.get(name, {})}
        chosen.append((name, options) if options else name)
    return chosen


@dataclass(frozen=True)
class PlacedSession:
    """A session and where its nodes run: ``placement`` names the provider(s) onnxruntime assigned."""

    session: ort.InferenceSession
    placement: str  # "all nodes on X", or "split between X and CPUExecutionProvider"


def open_placed_session(
    path, providers: list[str], threads: int | None, provider_options: dict[str, dict] | None = None
) -> PlacedSession:
    """A session, first with CPU fallback disabled when the first provider is not the CPU.

    ``get_providers()`` lists a provider even when it took no node; a session that cannot be
    created without the CPU proves a split, one that can proves every node is on the first
    provider (onnxruntime's ``session.disable_cpu_ep_fallback``).
    """
    primary = providers[0]
    if primary != "CPUExecutionProvider":
        strict = session_options(threads)
        strict.add_session_config_entry("session.disable_cpu_ep_fallback", "1")
        try:
            session = ort.InferenceSession(
                str(path), sess_options=strict, providers=_with_options([primary], provider_options)
            )
            return PlacedSession(session, f"all nodes on {primary}")
        except Exception:  # noqa: BLE001 - a node onnxruntime gives the CPU: open it with fallback below
            pass
    session = open_session(path, providers, threads, provider_options)
    if primary == "CPUExecutionProvider":
        return PlacedSession(session, "all nodes on CPUExecutionProvider")
    return PlacedSession(session, f"split between {session.get_providers()[0]} and CPUExecutionProvider")


def open_session(
    path, providers: list[str], threads: int | None, provider_options: dict[str, dict] | None = None
) -> ort.InferenceSession:
    """An InferenceSession, with onnxruntime's load errors turned into one line naming the file."""
    try:
        return ort.InferenceSession(
            str(path),
            sess_options=session_options(threads),
            providers=_with_options(providers, provider_options),
        )
    except Exception as error:  # onnxruntime raises its own exception types
        detail = " ".join(str(error).split())[:200]
        raise BundleError(f"{path}: onnxruntime cannot load this graph ({detail})") from None


def check_graph(bundle: Bundle, name: str, session: ort.InferenceSession) -> None:
    """Refuse, in one line, a graph whose inputs or outputs are not the ones the runtime binds.

    Names first (the manifest's signature), then each tensor's element type and shape from the
    session: a graph swapped for another, or another bundle's graph with its hashes resealed, is
    stopped here, before the first frame, instead of failing inside onnxruntime.
    """
    path = bundle.graph_path(name)
    inputs, outputs = bundle.graph_tensors(name)
    declared = (session.get_inputs(), session.get_outputs())
    have = tuple([arg.name for arg in args] for args in declared)
    want = tuple([spec.name for spec in specs] for specs in (inputs, outputs))
    if have != want:
        raise BundleError(
            f"{path}: graph '{name}' has inputs {have[0]} and outputs {have[1]}, the manifest says "
            f"{want[0]} and {want[1]} (a graph swapped for another?)"
        )
    for kind, specs, args in (("input", inputs, declared[0]), ("output", outputs, declared[1])):
        for spec, arg in zip(specs, args):
            if not spec.fits(arg.type, arg.shape):
                raise BundleError(
                    f"{path}: graph '{name}' {kind} '{spec.name}' is {arg.type} {shape_text(arg.shape)}, "
                    f"this bundle binds {spec} (a graph from another bundle?)"
                )


@dataclass
class ReadResult:
    """One memory read: the recalled feature, per-cube similarities, shifts, weights and the score."""

    readout: np.ndarray  # (1, C, h, w)
    similarity: np.ndarray  # (N,)
    shifts: np.ndarray  # (N, 2) int64
    weights: np.ndarray  # (N,)
    score: float
    score_map: np.ndarray  # (h, w): per-cell novelty the score summarises (the bundle's score mode)
    written: np.ndarray | None = None  # (N,) the writing vector, when the read was followed by its write


def resolve_residency(resident: str | None, providers: list[str], bundle: Bundle, lowering: str) -> str:
    """Where the memory lives between frames: as asked, or by default ``device`` on CUDA and TensorRT
    and ``host`` elsewhere. A bundle without the lowering's ``apply_write`` graph (format 5) can
    only be ``host``: said in one line."""
    if resident is None:
        resident = "device" if providers[0] in PROVIDER_DEVICES else "host"
    if resident not in RESIDENCIES:
        raise VismemError(f"unknown memory residency {resident!r}; choose from {', '.join(RESIDENCIES)}")
    apply_write = graph_name(APPLY_WRITE, lowering)
    if resident == "device" and not bundle.has_graph(apply_write):
        log.warning(
            "%s (bundle format %s) has no %s graph: the memory stays in host RAM "
            "(re-export the bundle to keep it on the device)",
            bundle.path,
            bundle.format_version,
            apply_write,
        )
        return "host"
    return resident


#: The state arrays a write replaces, by the write or apply-write output that holds their new value.
_STATE_OUTPUTS = {
    "new_memory_sqnorm": "memory_sqnorm",
    "new_usage_complement": "usage_complement",
    "new_memory_spectrum": "memory_spectrum",
    "new_memory_cells": "memory_cells",
}


def _state_arrays(resident: ResidentMemory) -> dict[str, np.ndarray]:
    """The resident memory's arrays by the graph input name they are bound to."""
    arrays = {
        "memory_spectrum": resident.spectrum,
        "memory_sqnorm": resident.sqnorm,
        "usage_complement": resident.usage_complement,
    }
    if resident.cells is not None:
        arrays["memory_cells"] = resident.cells
    return arrays


class HostMemory:
    """The memory in host arrays (``ResidentMemory``) that the graphs read in place through OrtValues
    sharing their memory; a write's cubes are put back with ``ResidentMemory.apply_write``."""

    #: Write outputs this residency keeps off the host: none.
    device_outputs: frozenset[str] = frozenset()

    def __init__(self, resident: ResidentMemory) -> None:
        self.resident = resident
        # Host OrtValues share the arrays' memory, so the in-place writes are what the next run sees.
        self._front = {
            name: ort.OrtValue.ortvalue_from_numpy(array, "cpu", 0)
            for name, array in _state_arrays(resident).items()
        }

    def front(self) -> dict[str, ort.OrtValue]:
        """The OrtValues the graphs bind as the state inputs, by input name."""
        return dict(self._front)

    def bind_output(self, binding: ort.IOBinding, name: str) -> None:
        """Never called: no output stays off the host (``device_outputs`` is empty)."""
        raise AssertionError(f"{name} is bound to the host in host residency")

    def commit(self, outputs: dict[str, np.ndarray]) -> None:
        self.resident.apply_write(
            outputs["written_cubes"],
            outputs["written_spectra"],
            outputs["new_memory_sqnorm"],
            outputs["new_usage_complement"],
            outputs.get("written_cells"),
        )

    def refill(self, initial: ResidentMemory) -> None:
        """Copy ``initial`` into the arrays onnxruntime is bound to."""
        source = _state_arrays(initial)
        for name, array in _state_arrays(self.resident).items():
            np.copyto(array, source[name])

    def snapshot(self) -> ResidentMemory:
        return self.resident


class DeviceMemory:
    """The memory in OrtValues onnxruntime owns on ``device``, two per state array (front and spare).

    A write's graph puts the new norms and usage into the spare buffers and leaves its written
    cubes on the device; ``apply_write`` scatters them into the spare spectrum (and cells); then
    front and spare swap, so a failed run leaves the front buffers, the state, as they were.
    Only ``snapshot`` (``MemoryEngine.state``) copies the memory to the host.
    """

    #: Write outputs that stay on the device: the written cubes (inputs of apply_write), norms and usage.
    device_outputs = frozenset(
        ("written_cubes", "written_spectra", "written_cells", "new_memory_sqnorm", "new_usage_complement")
    )

    def __init__(
        self,
        resident: ResidentMemory,
        bound: dict[str, ort.OrtValue],
        device: str,
        apply_session: ort.InferenceSession,
    ) -> None:
        self.device = device
        self._bound = bound
        self._apply = apply_session
        self._apply_inputs = [arg.name for arg in apply_session.get_inputs()]
        self._apply_outputs = [arg.name for arg in apply_session.get_outputs()]
        # Built apart from ``bound``: an allocation failing part-way (device out of memory) leaves the
        # engine's bound state as it was; ``MemoryEngine.load`` binds ``front()`` once all exist.
        self._buffers: dict[str, list[ort.OrtValue]] = {}
        for name, array in _state_arrays(resident).items():
            pair = [
                ort.OrtValue.ortvalue_from_shape_and_type(array.shape, array.dtype, device, 0) for _ in "ab"
            ]
            pair[0].update_inplace(np.ascontiguousarray(array))
            self._buffers[name] = pair

    def front(self) -> dict[str, ort.OrtValue]:
        """The front buffers, the state, by graph input name: what the graphs bind."""
        return {name: pair[0] for name, pair in self._buffers.items()}

    def _spare(self, output: str) -> ort.OrtValue:
        return self._buffers[_STATE_OUTPUTS[output]][1]

    def _swap(self, output: str) -> None:
        name = _STATE_OUTPUTS[output]
        pair = self._buffers[name]
        pair.reverse()
        self._bound[name] = pair[0]

    def bind_output(self, binding: ort.IOBinding, name: str) -> None:
        """A written cube output to device memory onnxruntime allocates (its size varies); the new norms
        and usage to the spare buffers."""
        if name in _STATE_OUTPUTS:
            binding.bind_ortvalue_output(name, self._spare(name))
        else:
            binding.bind_output(name, self.device)

    def commit(self, outputs: dict[str, ort.OrtValue | np.ndarray]) -> None:
        """Scatter the written cubes into the spare spectrum (skipped when none was written), then swap."""
        if outputs["written_cubes"].shape()[0]:
            binding = self._apply.io_binding()
            for name in self._apply_inputs:
                binding.bind_ortvalue_input(name, outputs[name] if name in outputs else self._bound[name])
            for name in self._apply_outputs:
                binding.bind_ortvalue_output(name, self._spare(name))
            self._apply.run_with_iobinding(binding)
            for name in self._apply_outputs:
                self._swap(name)
        for name in ("new_memory_sqnorm", "new_usage_complement"):
            self._swap(name)

    def refill(self, initial: ResidentMemory) -> None:
        """Copy ``initial`` from the host into the front buffers (a reset: no new OrtValues)."""
        for name, array in _state_arrays(initial).items():
            self._buffers[name][0].update_inplace(np.ascontiguousarray(array))

    def snapshot(self) -> ResidentMemory:
        """The memory copied to the host: the only place it leaves the device."""
        arrays = {name: np.array(pair[0].numpy(), copy=True) for name, pair in self._buffers.items()}
        return ResidentMemory(
            arrays["memory_spectrum"],
            arrays["memory_sqnorm"],
            arrays["usage_complement"],
            arrays.get("memory_cells"),
        )


class MemoryEngine:
    """The bundle's read, write and step graphs in one DFT lowering (``dft``: op, matmul or auto) over a
    memory state that stays where the graphs run it: ``resident`` host or device (module docstring;
    by default device on CUDA and TensorRT, host elsewhere)."""

    def __init__(
        self,
        bundle: Bundle,
        state: MemoryState,
        providers: list[str] | None = None,
        threads: int | None = None,
        dft: str | None = None,
        resident: str | None = None,
    ) -> None:
        self.bundle = bundle
        self.providers = resolve_providers(providers)
        self.lowering = resolve_lowering(dft, self.providers)
        self._dtype = np.dtype(DFT_LOWERINGS[self.lowering])
        self._signatures = bundle.signatures  # built once: _run looks them up every frame
        self.device = PROVIDER_DEVICES.get(self.providers[0], "cpu")
        #: "host" or "device": where the memory state lives between frames.
        self.residency = resolve_residency(resident, self.providers, bundle, self.lowering)
        #: Graph file name (read, read_matmul, ...) -> where its nodes run, for the start-up output.
        self.placement: dict[str, str] = {}
        self._sessions: dict[str, ort.InferenceSession] = {}
        graphs = (*MEMORY_GRAPHS, *((APPLY_WRITE,) if self.residency == "device" else ()))
        for graph in graphs:
            name = graph_name(graph, self.lowering)
            placed = open_placed_session(bundle.graph_path(name), self.providers, threads)
            check_graph(bundle, name, placed.session)
            self._sessions[graph], self.placement[name] = placed.session, placed.placement
        self.read_session, self.write_session, self.step_session = (
            self._sessions[graph] for graph in MEMORY_GRAPHS
        )
        #: Where the state and the inputs bound with it (rates, cell projection) are held.
        self._state_device = self.device if self.residency == "device" else "cpu"
        self._projection = bundle.cell_projection()
        self._memory: HostMemory | DeviceMemory | None = None
        self._initial: ResidentMemory | None = None  # the bundle's initial memory, once keep_initial ran
        # Graph inputs by name: the memory state, the rates, and the nearest-cell inputs if any.
        self._bound: dict[str, ort.OrtValue] = {}
        if self._projection is not None:
            self._bound["cell_projection"] = self._ortvalue(self._projection, self._state_device)
        self.reading_rate = bundle.memory.reading_rate
        self.writing_rate = bundle.memory.writing_rate
        self.load(state)

    # The rates are kept as float32 OrtValues beside the state, rebuilt only when set.
    @property
    def reading_rate(self) -> float:
        """gamma_r, the sharpness of the reading vector (> 0; the manifest's value at start)."""
        return self._reading_rate

    @reading_rate.setter
    def reading_rate(self, value: float) -> None:
        self._reading_rate = self._set_rate("reading_rate", value)

    @property
    def writing_rate(self) -> float:
        """gamma_w, the sharpness of the writing vector (> 0; the manifest's value at start)."""
        return self._writing_rate

    @writing_rate.setter
    def writing_rate(self, value: float) -> None:
        self._writing_rate = self._set_rate("writing_rate", value)

    def _set_rate(self, name: str, value: float) -> float:
        rate = float(value)
        if not (np.isfinite(rate) and rate > 0):
            raise VismemError(f"{name} must be a finite number > 0, got {value!r}")
        rate32 = np.float32(rate)
        shape = RATE_SHAPES[self.lowering]
        self._bound[name] = self._ortvalue(
            np.array(rate32, dtype=np.float32).reshape(shape), self._state_device
        )
        return float(rate32)

    def _ortvalue(self, array: np.ndarray, device: str | None = None) -> ort.OrtValue:
        return ort.OrtValue.ortvalue_from_numpy(np.ascontiguousarray(array), device or self.device, 0)

    def load(self, state: MemoryState) -> None:
        """Replace the memory with ``state`` (canonical, checked against the bundle's shapes)."""
        self.bundle.check_state(state, "memory state")
        if not state.is_finite():
            raise VismemError("refusing to load a memory state with non-finite values")
        resident = to_resident(state, self._projection, self._dtype)
        if self.residency == "device":
            memory = DeviceMemory(resident, self._bound, self.device, self._sessions[APPLY_WRITE])
        else:
            memory = HostMemory(resident)
        # Only once the new memory is whole: its buffers bound and it the engine's memory, together.
        self._bound.update(memory.front())
        self._memory = memory

    def keep_initial(self) -> None:
        """Load the bundle's initial memory once and keep it in RAM in the graphs' resident form
        (as much RAM again as the memory), so that ``reset`` costs a copy."""
        if self._initial is None:
            self._initial = to_resident(self.bundle.initial_state(), self._projection, self._dtype)

    def reset(self) -> None:
        """Refill the memory in place with the bundle's initial memory (MAV_CMD_USER_1): a copy of
        the arrays ``keep_initial`` holds, so no disk read, no DFT and no new OrtValues; the buffers
        stay the ones onnxruntime is bound to. The rates are kept."""
        self.keep_initial()
        self._memory.refill(self._initial)

    def checkpoint(self) -> ResidentMemory:
        """A copy of the memory as the graphs hold it, which :meth:`restore` puts back exactly in every
        DFT lowering (``state`` and ``load`` go through the float32 spatial state, which the matmul
        lowering's float32 spectrum does not round-trip bit for bit)."""
        snapshot = self._memory.snapshot()
        return ResidentMemory(
            snapshot.spectrum.copy(),
            snapshot.sqnorm.copy(),
            snapshot.usage_complement.copy(),
            None if snapshot.cells is None else snapshot.cells.copy(),
        )

    def restore(self, checkpoint: ResidentMemory) -> None:
        """Put a :meth:`checkpoint` of this engine back in place (a copy into the bound buffers)."""
        self._memory.refill(checkpoint)

    def state(self) -> MemoryState:
        """The current memory as a canonical spatial state (a copy; from the device if it lives there)."""
        return from_resident(self._memory.snapshot(), self.bundle.feature_shape)

    def _feature(self, feature: np.ndarray | ort.OrtValue) -> ort.OrtValue:
        if isinstance(feature, ort.OrtValue):
            return feature
        return self._ortvalue(np.asarray(feature, dtype=np.float32))

    def _run(
        self,
        graph: str,
        feature: np.ndarray | ort.OrtValue,
        commit: bool = False,
        before_commit: Callable[[dict[str, np.ndarray]], None] | None = None,
    ) -> dict[str, np.ndarray]:
        """One graph run with the state and rates bound by name; the outputs that come to the host, by name.

        ``commit``: the run is a write, whose result replaces the memory (kept on the device in
        device residency: its written cubes are then not among the returned outputs);
        ``before_commit(outputs)`` runs first, while the memory is still the one the graph read.
        """
        session = self._sessions[graph]
        inputs, outputs = self._signatures[graph]
        binding = session.io_binding()
        binding.bind_ortvalue_input("feature", self._feature(feature))
        for name in inputs[1:]:
            binding.bind_ortvalue_input(name, self._bound[name])
        kept = self._memory.device_outputs if commit else frozenset()
        for name in outputs:  # in the graph's order: get_outputs() returns them in binding order
            if name in kept:
                self._memory.bind_output(binding, name)
            else:
                binding.bind_output(name, "cpu")
        session.run_with_iobinding(binding)
        values = dict(zip(outputs, binding.get_outputs()))
        arrays = {name: value.numpy() for name, value in values.items() if name not in kept}
        if commit:
            if before_commit is not None:
                before_commit(arrays)
            # host residency keeps no output on the device: the host arrays are all the write needs
            self._memory.commit({**values, **arrays} if kept else arrays)
        return arrays

    @staticmethod
    def _read_output(outputs: dict[str, np.ndarray]) -> ReadResult:
        return ReadResult(
            outputs["readout"],
            outputs["similarity"],
            outputs["shifts"],
            outputs["read_weights"],
            float(outputs["score"]),
            outputs["score_map"],
        )

    def run_graph(self, graph: str, feature: np.ndarray | ort.OrtValue) -> dict[str, np.ndarray]:
        """Every output of one graph ("read", "write" or "step") by name, on the host; the memory left
        unchanged."""
        return self._run(graph, feature)

    def read(self, feature: np.ndarray | ort.OrtValue) -> ReadResult:
        """Recall the memory for one feature (1, C, h, w); the memory is not changed."""
        return self._read_output(self._run("read", feature))

    def write(self, feature: np.ndarray | ort.OrtValue) -> np.ndarray:
        """Write one feature into the memory; returns the writing vector w (N,)."""
        return self._run("write", feature, commit=True)["write_weights"]

    def observe(
        self,
        feature: np.ndarray | ort.OrtValue,
        before_write: Callable[[ReadResult], None] | None = None,
    ) -> ReadResult:
        """Online learning for one frame in the fused step graph: read and score, then write.

        Returns the read, computed before the write (paper section V-C); ``written`` holds the
        writing vector. ``before_write(read)`` runs between the two, while the memory is still the
        one the frame was read against: what it reads (:meth:`read`) does not see this frame.
        """
        held: list[ReadResult] = []

        def hand_over(outputs: dict[str, np.ndarray]) -> None:
            read = self._read_output(outputs)
            read.written = outputs["write_weights"]
            held.append(read)
            if before_write is not None:
                before_write(read)

        self._run("step", feature, commit=True, before_commit=hand_over)
        return held[0]
