"""Answering through ONNX Runtime: the frozen image encoder, the MiniLM question encoder and
the strong model's answer heads, each exported once from its torch module (training keeps
torch).

At batch 1 on 2 CPU cores ONNX Runtime runs EfficientNet-Lite ~2.9x faster than torch (its
NCHWc convolutions and fused graph), MiniLM ~2.5x and the 5-head ensemble ~1.4x
(runs/onnx_interim.md). Each graph is exported to a file in the user's cache
(`$WHYDRIVE_CACHE/onnx`, else `$XDG_CACHE_HOME/whydrive/onnx`, else `~/.cache/whydrive/onnx`)
whose name holds what it computes (encoder, input size, crop) and a hash of the weights, the
exporter's versions and this module's export format, so a stale file is never picked up.
Files are written under a temporary name and renamed, so no reader sees half of one; each
carries its key and torch's outputs on a probe input, checked at every load, so a damaged
file is rebuilt rather than used.

`make_runtime_image_encoder`, `make_runtime_sentences` and `make_runtime_head` return the ONNX
version, or the torch one where asked for (`runtime="torch"` or `WHYDRIVE_RUNTIME=torch`),
where the part is not one this module exports (VGG-19, the paper model, the baselines),
where onnx / onnxruntime are missing (one warning line per process), or where an export
fails (one warning line for that part).
"""

from __future__ import annotations

import hashlib
import inspect
import io
import json
import logging
import os
import threading
import uuid
import warnings
from importlib import metadata
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import nn

from whydrive.vqa.encoders import (
    LITE_MEAN,
    LITE_STD,
    EfficientNetLiteEncoder,
    ImageEncoder,
    SentenceEmbeddings,
    colour_maxima,
    make_image_encoder,
    minilm,
    pack_fine,
)

log = logging.getLogger(__name__)

RUNTIME_ENV = "WHYDRIVE_RUNTIME"
"""onnx (the default) or torch."""
THREADS_ENV = "WHYDRIVE_ORT_THREADS"
"""ONNX Runtime's intra-op threads per session; 2 by default (at most the machine's cores)."""
RUNTIMES = ("onnx", "torch")
EXPORT_FORMAT = 1
"""Goes into every file's key: bump it when an exported graph changes."""
OPSET = 17
PROBE_ATOL = 1e-4
"""How far a graph's first output on its probe input may be from torch's. ONNX Runtime
differs from torch by ~1e-5 on image features (0..6), ~1e-6 on logits, ~1e-7 on sentence
embeddings; a damaged weight moves them far more."""


def cache_dir() -> Path:
    """Where exported graphs are kept: $WHYDRIVE_CACHE/onnx, else ~/.cache/whydrive/onnx."""
    root = os.environ.get("WHYDRIVE_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "whydrive")
    return Path(root) / "onnx"


def chosen_runtime(runtime: str | None = None) -> str:
    """`runtime`, else $WHYDRIVE_RUNTIME, else onnx."""
    value = (runtime or os.environ.get(RUNTIME_ENV) or "onnx").strip().lower()
    if value not in RUNTIMES:
        src = "runtime" if runtime else f"${RUNTIME_ENV}"
        raise ValueError(f"{src} is {value!r}, expected onnx or torch")
    return value


def default_threads() -> int:
    env = os.environ.get(THREADS_ENV)
    if env:
        try:
            n = int(env)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"${THREADS_ENV} is {env!r}, expected a whole number >= 1")
        return n
    return max(1, min(2, os.cpu_count() or 1))


_missing_said = False
_EXPORT_LOCK = threading.Lock()


def onnx_available() -> bool:
    """Whether onnxruntime and onnx import; where not, says so once per process."""
    global _missing_said
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError as e:
        if not _missing_said:
            log.warning("%s; answering on torch (pip install onnxruntime onnx)", e)
            _missing_said = True
        return False
    return True


def runtime_of(part: object) -> str:
    """onnx or torch: which runtime an encoder, sentence encoder or head runs on."""
    return getattr(part, "runtime", "torch")


def _versions(*packages: str) -> str:
    parts = [f"torch {torch.__version__.split('+')[0]}"]
    for pkg in ("onnx", *packages):
        try:
            parts.append(f"{pkg} {metadata.version(pkg)}")
        except metadata.PackageNotFoundError:
            parts.append(f"{pkg} -")
    return ", ".join(parts)


def weights_key(what: str, module: nn.Module, *packages: str) -> str:
    """Hash of `what` (the graph's name and shapes), `module`'s weights, the source of its
    layers' classes (a changed `forward` with the same weights is another graph), the
    exporter's and `packages`' versions and this module's export format: equal keys, equal
    graphs."""
    h = hashlib.sha256()
    h.update(f"{what}|fmt{EXPORT_FORMAT}|opset{OPSET}|{_versions(*packages)}".encode())
    for cls in sorted({type(m) for m in module.modules()}, key=lambda c: c.__qualname__):
        try:
            h.update(inspect.getsource(cls).encode())
        except (OSError, TypeError):  # no source at hand: its package's version stands in
            h.update(f"{cls.__module__}.{cls.__qualname__}".encode())
    for name, t in module.state_dict().items():
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.detach().contiguous().cpu().numpy().tobytes())
    return h.hexdigest()


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0][:200] if text else type(e).__name__


class CachedGraph:
    """An ONNX Runtime session on a graph exported once to `folder/<stem>-<key>.onnx`.

    `module` is the torch module to export where no usable file is cached; `probe` (a dict
    of arrays, in the order of its arguments, named as the graph's inputs) is both the
    export's example input and the input whose first output is checked at every load
    against the module's (as the export stored it). Every
    input and output's first axis is the batch (dynamic), and so are `more_axes`."""

    def __init__(self, stem: str, key: str, module: nn.Module,
                 probe: dict[str, np.ndarray], outputs: list[str],
                 folder: str | Path | None = None, threads: int | None = None,
                 more_axes: dict[str, dict[int, str]] | None = None) -> None:
        import onnxruntime  # noqa: F401 (fails early where it is missing)

        self.key = key
        self.probe = probe
        self.threads = default_threads() if threads is None else int(threads)
        folder = Path(folder) if folder is not None else cache_dir()
        self.path = folder / f"{stem}-{key[:16]}.onnx"
        self.rebuilt = False
        """Whether this load exported the graph (no usable file in the cache)."""
        self.session = None
        if self.path.exists():
            try:
                self.session = self._load(self.path.read_bytes())
            except Exception as e:  # a damaged or foreign file: say so and export afresh
                log.warning("cached ONNX graph %s is unusable (%s); rebuilding it", self.path,
                            _first_line(e))
        if self.session is None:
            blob = self._export(module, outputs, more_axes or {})
            self.session = self._load(blob)
            self.rebuilt = True
            try:
                self._write(blob)
            except OSError as e:  # a read-only cache still gets a working session
                log.warning("could not cache the ONNX graph at %s (%s); using it from memory",
                            self.path, e)
        self.input_names = [i.name for i in self.session.get_inputs()]

    def _options(self):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.intra_op_num_threads = self.threads
        so.inter_op_num_threads = 1
        # Spinning workers wait for a sibling the OS has descheduled: on 2 shared cores
        # that doubled Lite2's time (60 vs 31 ms); they sleep instead.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        so.log_severity_level = 3
        return so

    def _load(self, blob: bytes):
        import onnxruntime as ort

        sess = ort.InferenceSession(blob, self._options(), providers=["CPUExecutionProvider"])
        meta = sess.get_modelmeta().custom_metadata_map
        if meta.get("whydrive_key") != self.key:
            raise ValueError("its key does not match these weights")
        want = np.asarray(json.loads(meta["whydrive_probe"]), dtype=np.float32)
        got = sess.run(None, self.probe)[0].reshape(-1)
        if got.shape != want.shape or not np.allclose(got, want, rtol=0, atol=PROBE_ATOL):
            raise ValueError("its output on the probe input differs from torch's")
        return sess

    def _export(self, module: nn.Module, outputs: list[str], more_axes: dict) -> bytes:
        import onnx

        module.eval()
        args = tuple(torch.from_numpy(v) for v in self.probe.values())
        with torch.no_grad():
            out = module(*args)
        want = (out[0] if isinstance(out, tuple) else out).numpy().reshape(-1)
        axes: dict = {n: {0: "n"} for n in [*self.probe, *outputs]}
        for n, more in more_axes.items():
            axes[n] = {**axes[n], **more}
        buf = io.BytesIO()
        # The exporter keeps global state (one export at a time per process); it also
        # notes shapes and constant folding at every export.
        with _EXPORT_LOCK, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(module, args, buf, dynamo=False, opset_version=OPSET,
                              input_names=list(self.probe), output_names=outputs,
                              dynamic_axes=axes)
        model = onnx.load_from_string(buf.getvalue())
        for k, v in (("whydrive_key", self.key),
                     ("whydrive_probe", json.dumps([float(x) for x in want]))):
            entry = model.metadata_props.add()
            entry.key, entry.value = k, v
        return model.SerializeToString()

    def _write(self, blob: bytes) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}")
        try:
            with open(tmp, "wb") as f:
                f.write(blob)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        finally:
            tmp.unlink(missing_ok=True)

    def run(self, feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.session.run(None, feed)


# ---- the image encoder --------------------------------------------------------------------


def crop_and_resize(frames: list[np.ndarray], input_hw: tuple[int, int],
                    crop_top: float) -> np.ndarray:
    """(N, h, w, 3) uint8: `ImageEncoder.preprocess`'s pixels before normalisation."""
    h, w = input_hw
    out = np.empty((len(frames), h, w, 3), dtype=np.uint8)
    for i, f in enumerate(frames):
        f = np.asarray(f)
        if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3:
            raise ValueError(f"image frame {i} is {f.dtype} {f.shape}, expected uint8 RGB "
                             f"(height, width, 3)")
        if crop_top:
            f = np.ascontiguousarray(f[int(round(crop_top * f.shape[0])):])
        if f.shape[:2] != (h, w):
            f = np.asarray(Image.fromarray(f).resize((w, h), Image.BILINEAR))
        out[i] = f
    return out


class _ImageGraph(nn.Module):
    """uint8 NHWC frames -> (pooled, grid), normalised with the torch encoder's float ops (so
    the same numbers go into the CNN)."""

    def __init__(self, encoder: EfficientNetLiteEncoder) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = (x.permute(0, 3, 1, 2).float() - LITE_MEAN) / LITE_STD
        g = self.encoder.grid(x)
        return g.mean(dim=(2, 3)), g


class OnnxImageEncoder:
    """`ImageEncoder`'s interface (`encode`, `preprocess`, `channels`, `input_hw`,
    `crop_top`, `cache_name`, `name`) on ONNX Runtime, for an EfficientNet-Lite encoder.
    Raises on any failure to export or load (`make_runtime_image_encoder` falls back)."""

    runtime = "onnx"

    def __init__(self, encoder: EfficientNetLiteEncoder, cache: str | Path | None = None,
                 threads: int | None = None) -> None:
        self.name = encoder.name
        self.channels = encoder.channels
        self.input_hw: tuple[int, int] = tuple(encoder.input_hw)
        self.crop_top = float(encoder.crop_top)
        h, w = self.input_hw
        probe = {"frames": np.random.default_rng(0).integers(0, 256, (1, h, w, 3),
                                                             dtype=np.uint8)}
        was_training = encoder.net.training
        graph = _ImageGraph(encoder)
        # pack_fine and colour_maxima are functions, not layers: their source goes into the
        # key by hand.
        key = weights_key(f"{self.cache_name}|{LITE_MEAN}|{LITE_STD}|"
                          f"{inspect.getsource(pack_fine)}"
                          f"{inspect.getsource(colour_maxima) if encoder.colour else ''}",
                          graph, "efficientnet-lite-pytorch")
        self.graph = CachedGraph(self.cache_name, key, graph, probe, ["pooled", "grid"],
                                 cache, threads)
        encoder.net.train(was_training)  # exporting put it in eval mode: the caller's again
        self.path, self.rebuilt, self.threads = (self.graph.path, self.graph.rebuilt,
                                                 self.graph.threads)

    @property
    def cache_name(self) -> str:
        h, w = self.input_hw
        return f"{self.name}-{h}x{w}" + (f"-top{self.crop_top:g}" if self.crop_top else "")

    def preprocess(self, frames: list[np.ndarray]) -> np.ndarray:
        """(N, h, w, 3) uint8, cropped and resized: the graph normalises."""
        return crop_and_resize(frames, self.input_hw, self.crop_top)

    def encode(self, frames: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor]:
        """(pooled (N, C), grid (N, C, h, w)) as the torch encoder's `encode`."""
        pooled, grid = self.graph.run({"frames": self.preprocess(frames)})
        return torch.from_numpy(pooled), torch.from_numpy(grid)


def make_runtime_image_encoder(name: str, input_hw: tuple[int, int],
                               weights: str | None = None, crop_top: float = 0.0,
                               runtime: str | None = None, cache: str | Path | None = None,
                               threads: int | None = None
                               ) -> ImageEncoder | OnnxImageEncoder:
    """`make_image_encoder`'s encoder for answering: through ONNX Runtime unless `runtime`
    (or $WHYDRIVE_RUNTIME) says torch; torch too, with one warning, where that fails."""
    enc = make_image_encoder(name, input_hw, weights, crop_top)
    if chosen_runtime(runtime) == "torch" or not isinstance(enc, EfficientNetLiteEncoder) \
            or not onnx_available():
        return enc
    try:
        return OnnxImageEncoder(enc, cache, threads)
    except Exception as e:  # any failure leaves the torch encoder, which works
        log.warning("ONNX Runtime image encoder unavailable (%s: %s); using torch",
                    type(e).__name__, _first_line(e))
        return enc


# ---- the question encoder -----------------------------------------------------------------


class _SentenceGraph(nn.Module):
    """Token ids -> MiniLM's sentence embedding: BERT, mean over the real tokens, L2 norm
    (sentence-transformers' Transformer, Pooling(mean), Normalize)."""

    def __init__(self, bert: nn.Module) -> None:
        super().__init__()
        self.bert = bert

    def forward(self, input_ids: torch.Tensor, attention_mask: torch.Tensor,
                token_type_ids: torch.Tensor) -> torch.Tensor:
        h = self.bert(input_ids=input_ids, attention_mask=attention_mask,
                      token_type_ids=token_type_ids).last_hidden_state
        m = attention_mask.unsqueeze(-1).to(h.dtype)
        e = (h * m).sum(1) / m.sum(1).clamp_min(1e-9)
        return nn.functional.normalize(e, p=2.0, dim=1)


class OnnxSentenceEmbeddings:
    """`SentenceEmbeddings` (MiniLM, 384-d, memoised per text) with the transformer on ONNX
    Runtime; tokenising stays sentence-transformers' own. Like the torch one it loads MiniLM
    on the first question (importing sentence-transformers takes seconds); where the export
    fails then, it says so once and answers with the torch one."""

    dim = SentenceEmbeddings.dim
    _FEATURES = ("input_ids", "attention_mask", "token_type_ids")

    def __init__(self, cache: str | Path | None = None, threads: int | None = None) -> None:
        self._where, self._threads = cache, threads
        self.graph: CachedGraph | None = None
        self._torch: SentenceEmbeddings | None = None
        self._lock = threading.Lock()
        self._cache: dict[str, np.ndarray] = {}

    @property
    def runtime(self) -> str:
        return "torch" if self._torch is not None else "onnx"

    def load(self) -> None:
        """Load MiniLM and its graph now (else on the first question)."""
        with self._lock:
            if self.graph is not None or self._torch is not None:
                return
            try:
                self.graph = self._build()
            except Exception as e:
                log.warning("ONNX Runtime question encoder unavailable (%s: %s); using torch",
                            type(e).__name__, _first_line(e))
                self._torch = SentenceEmbeddings()

    def _build(self) -> CachedGraph:
        st = minilm()
        kinds = [type(m).__name__ for m in st]
        pooling = getattr(st[1], "get_config_dict", dict)()
        if kinds != ["Transformer", "Pooling", "Normalize"] or \
                pooling.get("pooling_mode", "mean") != "mean":
            raise ValueError(f"MiniLM is {kinds} with pooling {pooling}, expected "
                             f"Transformer, Pooling(mean), Normalize")
        bert = st[0].auto_model
        probe = self._features(["Why is the car doing this?", "Is the road clear ahead?"])
        was_training = bert.training
        module = _SentenceGraph(bert)
        graph = CachedGraph("all-minilm-l6-v2", weights_key("all-minilm-l6-v2", module,
                                                             "transformers"),
                            module, probe, ["embedding"], self._where,
                            self._threads, {n: {1: "tokens"} for n in self._FEATURES})
        bert.train(was_training)
        return graph

    @property
    def path(self) -> Path | None:
        return None if self.graph is None else self.graph.path

    @property
    def rebuilt(self) -> bool:
        return self.graph is not None and self.graph.rebuilt

    def _features(self, texts: list[str]) -> dict[str, np.ndarray]:
        f = minilm().preprocess(texts)
        return {k: np.ascontiguousarray(f[k].numpy().astype(np.int64)) for k in self._FEATURES}

    def __call__(self, questions: list[str]) -> torch.Tensor:
        todo = sorted({q for q in questions if q not in self._cache})
        if todo:
            self.load()
            if self._torch is not None:
                return self._torch(questions)
        for i in range(0, len(todo), 64):  # sentence-transformers' batches: padding stays short
            chunk = todo[i:i + 64]
            self._cache.update(zip(chunk, self.graph.run(self._features(chunk))[0],
                                   strict=True))
        return torch.from_numpy(np.stack([self._cache[q] for q in questions]))


def make_runtime_sentences(runtime: str | None = None, cache: str | Path | None = None,
                           threads: int | None = None
                           ) -> SentenceEmbeddings | OnnxSentenceEmbeddings:
    """The MiniLM question encoder for answering: ONNX Runtime unless `runtime` (or
    $WHYDRIVE_RUNTIME) says torch (and torch, with one warning, where the export fails)."""
    if chosen_runtime(runtime) == "torch" or not onnx_available():
        return SentenceEmbeddings()
    return OnnxSentenceEmbeddings(cache, threads)


# ---- the answer heads ---------------------------------------------------------------------


class _HeadGraph(nn.Module):
    """The strong model (one StrongVQA or an Ensemble of them) on positional inputs."""

    def __init__(self, model: nn.Module, names: list[str]) -> None:
        super().__init__()
        self.model, self.names = model, names

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.model(dict(zip(self.names, inputs, strict=True)))


class OnnxHead:
    """A strong model's forward (batch dict -> logits) on ONNX Runtime, all members in one
    graph. Raises where the model is not one it exports (`make_runtime_head` falls back)."""

    runtime = "onnx"

    def __init__(self, model: nn.Module, grid_shape: tuple[int, int, int],
                 cache: str | Path | None = None, threads: int | None = None) -> None:
        cfg = model.cfg
        if cfg.kind != "strong" or not (cfg.use_image and cfg.use_question):
            raise ValueError(f"the {cfg.kind} model (use_image {cfg.use_image}, use_question "
                             f"{cfg.use_question}) stays on torch")
        self.names = ["qvec", "grid"] + (["prev_grid"] if cfg.use_prev_frame else [])
        c, h, w = grid_shape
        rng = np.random.default_rng(0)
        qvec = rng.standard_normal((2, SentenceEmbeddings.dim)).astype(np.float32)
        qvec /= np.linalg.norm(qvec, axis=1, keepdims=True)
        probe = {"qvec": qvec,
                 "grid": (6.0 * rng.random((2, c, h, w))).astype(np.float32),
                 "prev_grid": (6.0 * rng.random((2, c, h, w))).astype(np.float32)}
        probe = {k: probe[k] for k in self.names}
        was_training = model.training

        stem = f"head-{cfg.kind}-{c}x{h}x{w}"
        graph = _HeadGraph(model, self.names)
        self.graph = CachedGraph(stem, weights_key(f"{stem}|{cfg!r}|{self.names}", graph),
                                 graph, probe, ["logits"],
                                 cache, threads)
        model.train(was_training)
        self.cfg = cfg
        self.path, self.rebuilt, self.threads = (self.graph.path, self.graph.rebuilt,
                                                 self.graph.threads)

    def __call__(self, batch: dict) -> torch.Tensor:
        feed = {k: np.ascontiguousarray(batch[k].detach().numpy(), dtype=np.float32)
                for k in self.names}
        return torch.from_numpy(self.graph.run(feed)[0])


def make_runtime_head(model: nn.Module, grid_shape: tuple[int, int, int],
                      runtime: str | None = None, cache: str | Path | None = None,
                      threads: int | None = None) -> nn.Module | OnnxHead:
    """The model's forward for answering: ONNX Runtime for the strong model unless `runtime`
    (or $WHYDRIVE_RUNTIME) says torch; the torch model otherwise, with one warning where the
    export fails."""
    cfg = model.cfg
    if chosen_runtime(runtime) == "torch" or cfg.kind != "strong" or \
            not (cfg.use_image and cfg.use_question) or not onnx_available():
        return model
    try:
        return OnnxHead(model, grid_shape, cache, threads)
    except Exception as e:
        log.warning("ONNX Runtime answer head unavailable (%s: %s); using torch",
                    type(e).__name__, _first_line(e))
        return model
