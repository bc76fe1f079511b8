"""Framework-neutral weights file of the IDF MLP (``.npz``), loadable without torch.

Architecture ``idf-mlp`` v1 (paper, section III)::

    x  = [q, cos q, sin q, y]                    # 3*dof + 3 features (24 for 7 joints)
    h0 = relu(W0 x + b0)                         # hidden[0] units
    h_i = relu(W_i h_{i-1} + b_i)                # i = 1 .. L-1, L = len(hidden)
    h_s = relu(W_s [h_{s-1}, x] + b_s)           # s = skip_layer: the input is re-injected
    Γ  = W_L h_{L-1} + b_L                       # outputs (one per link), metres

Arrays in the file: ``W0 .. WL`` with shape (out, in) float32 and ``b0 .. bL`` with shape (out,);
``W_s`` has ``hidden[s-1] + n_features`` columns ordered [h_{s-1}, x]. Any input or output
normalization used in training is folded into W0/b0 and W_L/b_L at export, so q is in rad, y in
metres (base frame) and Γ in metres. ``meta`` is a JSON string (see :class:`IdfWeights`).
"""

from __future__ import annotations

import hashlib

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from idf.errors import ModelFormatError
from idf.files import save_npz
from idf.model.data import read_npz

FORMAT = "idf-mlp"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class Architecture:
    dof: int = 7
    hidden: tuple[int, ...] = (256, 256, 256, 256, 256)
    skip_layer: int = 3
    outputs: int = 9
    activation: str = "relu"
    features: str = "q,cos_q,sin_q,y"

    @property
    def n_features(self) -> int:
        return 3 * self.dof + 3

    def layer_shapes(self) -> list[tuple[int, int]]:
        """(out, in) of W0 .. WL."""
        shapes = []
        prev = self.n_features
        for i, h in enumerate(self.hidden):
            inp = prev + (self.n_features if i == self.skip_layer else 0)
            shapes.append((h, inp))
            prev = h
        shapes.append((self.outputs, prev))
        return shapes

    def validate(self) -> None:
        def count(v, lo: int = 1) -> bool:  # an integer ≥ lo (JSON numbers as 7.0 or "7" are not)
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo

        hidden_ok = isinstance(self.hidden, tuple) and len(self.hidden) > 0 and all(count(h) for h in self.hidden)
        if not (hidden_ok and count(self.dof) and count(self.outputs) and count(self.skip_layer, 0)):
            raise ModelFormatError(
                f"architecture: dof {self.dof!r}, outputs {self.outputs!r}, skip_layer {self.skip_layer!r}, "
                f"hidden {self.hidden!r}: expected positive integers (a non-empty tuple of them for hidden)"
            )
        if self.activation != "relu" or self.features != "q,cos_q,sin_q,y":
            raise ModelFormatError(
                f"architecture: activation {self.activation!r} / features {self.features!r} "
                f"unsupported; expected 'relu' / 'q,cos_q,sin_q,y'"
            )
        if not (0 < self.skip_layer < len(self.hidden)):
            raise ModelFormatError(
                f"architecture: skip_layer {self.skip_layer} must be in [1, {len(self.hidden) - 1}]"
            )


@dataclass
class IdfWeights:
    """Weights and metadata of one model.

    ``meta`` keys (all JSON): ``robot``, ``link_names``, ``joint_names``, ``lower``, ``upper``
    (rad), ``units`` ({"q": "rad", "y": "m", "output": "m"}), ``training`` (command, data hash,
    seed, ...), ``metrics`` (rmse_cm, acc_5cm, ...). ``model_id`` is derived from the weights.
    """

    arch: Architecture
    weights: list[np.ndarray]
    biases: list[np.ndarray]
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.arch.validate()
        shapes = self.arch.layer_shapes()
        if len(self.weights) != len(shapes) or len(self.biases) != len(shapes):
            raise ModelFormatError(
                f"weights: expected {len(shapes)} layers, got {len(self.weights)} weights and "
                f"{len(self.biases)} biases"
            )
        for i, (w, b, (o, n)) in enumerate(zip(self.weights, self.biases, shapes)):
            if w.shape != (o, n) or b.shape != (o,):
                raise ModelFormatError(
                    f"layer {i}: W{i} {w.shape} / b{i} {b.shape}, expected ({o}, {n}) / ({o},)"
                )
            if w.dtype.kind not in "fiu" or b.dtype.kind not in "fiu":
                raise ModelFormatError(f"layer {i}: W{i} / b{i} are {w.dtype} / {b.dtype}, expected real numbers")
        with np.errstate(over="ignore"):  # checked below: a float64 value beyond float32's range becomes inf
            self.weights = [np.ascontiguousarray(w, np.float32) for w in self.weights]
            self.biases = [np.ascontiguousarray(b, np.float32) for b in self.biases]
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
                raise ModelFormatError(f"layer {i}: weights are not finite in float32")

    @property
    def model_id(self) -> str:
        """``<robot>-<12 hex of the weights' sha256>``: changes whenever any weight changes."""
        h = hashlib.sha256()
        for w, b in zip(self.weights, self.biases):
            h.update(w.tobytes())
            h.update(b.tobytes())
        return f"{self.meta.get('robot', 'robot')}-{h.hexdigest()[:12]}"

    @staticmethod
    def random(arch: Architecture | None = None, seed: int = 0, meta: dict | None = None) -> "IdfWeights":
        """He-initialized weights (for tests before a trained model exists)."""
        arch = arch or Architecture()
        rng = np.random.default_rng(seed)
        ws, bs = [], []
        for o, n in arch.layer_shapes():
            ws.append(rng.normal(0.0, np.sqrt(2.0 / n), size=(o, n)).astype(np.float32))
            bs.append(rng.normal(0.0, 0.05, size=o).astype(np.float32))
        return IdfWeights(arch, ws, bs, dict(meta or {}))

    # --------------------------------------------------------------------------- reference
    def features(self, q: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.concatenate([q, np.cos(q), np.sin(q), y], axis=-1)

    def forward(self, q: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Γ for pairs (N, dof) × (N, 3) → (N, outputs), float64 numpy (a slow reference)."""
        x = self.features(np.asarray(q, np.float64), np.asarray(y, np.float64))
        h = x
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            inp = np.concatenate([h, x], axis=-1) if i == self.arch.skip_layer else h
            h = inp @ w.T.astype(np.float64) + b
            if i < last:
                h = np.maximum(h, 0.0)
        return h


def save_weights(path: str | os.PathLike, model: IdfWeights) -> None:
    """Write ``model`` to ``path`` (.npz), atomically (a temp file renamed into place)."""
    meta = dict(model.meta)
    meta.update(
        format=FORMAT,
        format_version=FORMAT_VERSION,
        architecture={**asdict(model.arch), "hidden": list(model.arch.hidden)},
        model_id=model.model_id,
    )
    arrays = {f"W{i}": w for i, w in enumerate(model.weights)}
    arrays.update({f"b{i}": b for i, b in enumerate(model.biases)})
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    save_npz(path, **arrays)


def load_weights(
    path: str | os.PathLike,
    expect_links: tuple[str, ...] | list[str] | None = None,
    expect_joints: tuple[str, ...] | list[str] | None = None,
) -> IdfWeights:
    """Read and validate a weights file; optionally check it was trained for these links/joints."""
    path = Path(path)
    data = read_npz(path, lambda why: ModelFormatError(f"{path}: not a readable .npz weights file ({why})"))
    if "meta" not in data:
        raise ModelFormatError(f"{path}: no 'meta' entry; not an {FORMAT} file")
    try:
        meta = json.loads(str(data["meta"]))
    except json.JSONDecodeError as exc:
        raise ModelFormatError(f"{path}: meta is not JSON ({exc})") from exc
    if not isinstance(meta, dict):
        raise ModelFormatError(f"{path}: meta is a JSON {type(meta).__name__}, expected an object")
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise ModelFormatError(
            f"{path}: format {meta.get('format')!r} v{meta.get('format_version')}, "
            f"expected {FORMAT!r} v{FORMAT_VERSION}"
        )
    if not isinstance(meta.get("architecture"), dict):
        raise ModelFormatError(f"{path}: bad architecture metadata (architecture: expected an object, "
                               f"got {type(meta.get('architecture')).__name__})")
    try:
        a = dict(meta["architecture"])
        a["hidden"] = tuple(a["hidden"])
        arch = Architecture(**a)
        arch.validate()  # (before layer_shapes, which trusts the field types)
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFormatError(f"{path}: bad architecture metadata ({exc})") from exc
    n = len(arch.layer_shapes())
    try:
        ws = [data[f"W{i}"] for i in range(n)]
        bs = [data[f"b{i}"] for i in range(n)]
    except KeyError as exc:
        raise ModelFormatError(f"{path}: missing array {exc}; expected W0..W{n-1}, b0..b{n-1}") from exc
    for key, want in (("link_names", expect_links), ("joint_names", expect_joints)):
        if want is not None and list(meta.get(key, [])) != list(want):
            raise ModelFormatError(f"{path}: {key} {meta.get(key)} do not match expected {list(want)}")
    stored_id = meta.pop("model_id", None)
    for k in ("format", "format_version", "architecture"):
        meta.pop(k, None)
    model = IdfWeights(arch, ws, bs, meta)
    if stored_id is not None and stored_id != model.model_id:
        raise ModelFormatError(f"{path}: model_id {stored_id} does not match its weights ({model.model_id})")
    return model


