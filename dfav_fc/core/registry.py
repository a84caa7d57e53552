"""Update gate and versioned, crash-safe model registry.

``gate`` decides whether a candidate model may replace the current one: every coefficient
finite and bounded, and a strictly lower prediction error on held-out recent data.

``ModelRegistry`` keeps every accepted model as one JSON file per version plus a ``latest``
pointer. Each file is written atomically (temporary file in the same directory, flush,
``os.fsync``, ``os.replace``, fsync of the directory), so a crash at any instant leaves
either the old or the new complete file, never a torn one. Each record carries a sha256
of its canonical coefficient payload, verified on load; a file that fails to parse or to
verify (disk corruption, a hand edit, a non-atomic writer) is renamed to ``*.corrupt`` and
skipped, and loading falls back to the newest intact version. Version ids are monotonic
across restarts (quarantined ids are never reused). Times are passed in by the caller
(``t_us``): the core reads no clock.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import os
import re
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dfav_fc.core.sindy import SparseModel

FORMAT = "dfav-sparse-model/1"
LATEST = "latest.json"
_VERSION_RE = re.compile(r"^model_v(\d{6,})\.json")
log = logging.getLogger("dfav_fc.registry")


# --------------------------------------------------------------------------- gate


def holdout_rmse(model: SparseModel, theta: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per-output RMSE of the model's prediction on a window."""
    resid = np.asarray(y, dtype=float) - model.predict(theta)
    return np.sqrt(np.mean(resid**2, axis=0))


def _normalised_rmse(rmse: np.ndarray, scale: np.ndarray) -> float:
    """One number across outputs in different units: RMS of RMSE_i / noise_i."""
    return float(np.sqrt(np.mean((rmse / scale) ** 2)))


def gate(candidate: SparseModel, current: SparseModel | None, Theta_holdout: np.ndarray,
         Y_holdout: np.ndarray, max_abs_coef: float, probe_theta: np.ndarray | None = None,
         probe_limit: np.ndarray | None = None) -> tuple[bool, str, dict[str, Any]]:
    """Accept ``candidate`` only if finite, bounded, sane off the data and better on holdout.

    "Better" is a strictly lower holdout RMSE, each output normalised by the current
    model's baseline noise (so m/s^2 and rad/s^2 outputs are comparable). The first baseline
    must beat the physics-only model (zero discrepancy): a fit of poorly excited data that
    predicts worse than no correction at all is refused. With ``probe_theta`` (library rows
    of states near the data, perturbed), every predicted output must stay within
    ``max(probe_limit, 3 max|Y_holdout|)``: a model whose cancelling terms blow up just
    outside its data would
    otherwise be handed to the MPC. Returns (accepted, reason, metrics).
    """
    theta = np.asarray(Theta_holdout, dtype=float)
    y = np.asarray(Y_holdout, dtype=float)
    metrics: dict[str, Any] = {"n_holdout": int(theta.shape[0]) if theta.ndim == 2 else 0}
    coef = candidate.coef
    if not np.all(np.isfinite(coef)):
        return False, "non-finite coefficients", metrics
    max_coef = float(np.max(np.abs(coef))) if coef.size else 0.0
    metrics["max_abs_coef"] = max_coef
    if max_coef > max_abs_coef:
        return False, f"coefficient {max_coef:.3g} exceeds bound {max_abs_coef:.3g}", metrics
    if theta.ndim != 2 or theta.shape[0] == 0 or y.shape != (theta.shape[0], coef.shape[1]):
        return False, "empty or malformed holdout window", metrics
    if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(y))):
        return False, "non-finite holdout data", metrics
    rmse_new = holdout_rmse(candidate, theta, y)
    if not np.all(np.isfinite(rmse_new)):
        return False, "non-finite holdout prediction", metrics
    ref = current if current is not None else candidate
    scale = np.where(ref.noise_rms > 0, ref.noise_rms, 1.0)
    metrics["rmse_candidate"] = rmse_new.tolist()
    metrics["score_candidate"] = _normalised_rmse(rmse_new, scale)
    if probe_theta is not None and probe_limit is not None and probe_theta.size:
        worst = probe_ratios(coef, probe_theta, probe_limit, y)
        metrics["probe_worst_ratio"] = float(np.max(worst))
        if not np.max(worst) <= 1.0:
            j = int(np.argmax(worst))
            return False, (f"extrapolates: output {j} reaches {worst[j]:.3g} x its limit "
                           f"near the data"), metrics
    if current is None:
        rmse_zero = np.sqrt(np.mean(y**2, axis=0))
        metrics["score_physics_only"] = _normalised_rmse(rmse_zero, scale)
        if not metrics["score_candidate"] < metrics["score_physics_only"]:
            return False, (f"baseline no better than physics alone "
                           f"({metrics['score_candidate']:.4g} >= "
                           f"{metrics['score_physics_only']:.4g})"), metrics
        return True, "accepted: first model, better than physics alone", metrics
    if current.feature_names != candidate.feature_names:
        return False, "candidate and current use different libraries", metrics
    rmse_cur = holdout_rmse(current, theta, y)
    metrics["rmse_current"] = rmse_cur.tolist()
    metrics["score_current"] = _normalised_rmse(rmse_cur, scale)
    if not metrics["score_candidate"] < metrics["score_current"]:
        return False, (f"holdout error not lower ({metrics['score_candidate']:.4g} >= "
                       f"{metrics['score_current']:.4g})"), metrics
    return True, "accepted: lower holdout error", metrics


def probe_ratios(coef: np.ndarray, probe_theta: np.ndarray, probe_limit: np.ndarray,
                 y: np.ndarray) -> np.ndarray:
    """Per output: largest |prediction| at the probe states over its limit (inf if NaN).

    The limit grows with what the data themselves show (3x their largest value).
    """
    pred = np.asarray(probe_theta, dtype=float) @ np.asarray(coef, dtype=float)
    limit = np.maximum(np.asarray(probe_limit, dtype=float),
                       3.0 * np.max(np.abs(np.asarray(y, dtype=float)), axis=0))
    worst = np.max(np.abs(pred), axis=0) / limit
    return np.where(np.all(np.isfinite(pred), axis=0), worst, np.inf)


def compose_per_output(candidates: Sequence[SparseModel], current: SparseModel | None,
                       Theta_holdout: np.ndarray, Y_holdout: np.ndarray,
                       max_abs_coef: float, probe_theta: np.ndarray | None = None,
                       probe_limit: np.ndarray | None = None, margin: float = 0.05,
                       max_terms: int | None = None,
                       free_terms: Sequence[np.ndarray | None] | None = None
                       ) -> tuple[SparseModel | None, list[int | None], dict[str, Any]]:
    """Choose each output's column among candidates ordered simplest first (Occam).

    The six outputs are separate regressions, so one output's bad fit (a yaw row built
    from collinear terms that blows up off the data) must not throw away another output's
    good one. Per output, starting from the current model's column (zeros = physics alone
    when there is none), a candidate's column replaces the choice only if it is finite,
    bounded, sane at the probe states and lowers that output's holdout RMSE by more than
    ``margin`` (relative): a richer model must earn its extra terms on data it was not
    fitted on. ``max_terms`` caps the coefficients of a chosen column that were fitted on
    the window (the caller derives it from the window's length: a short window cannot
    support many, and a holdout of a dozen samples cannot expose the overfit); by default
    every active term counts, ``free_terms[k]`` (per output) says otherwise for candidate k
    (an offset update fits one coefficient whatever the column holds). Returns the composed model
    (None if no output improved), the chosen candidate index per output (None = kept), and
    metrics. The composed model still has to pass ``gate``.
    """
    theta = np.asarray(Theta_holdout, dtype=float)
    y = np.asarray(Y_holdout, dtype=float)
    if not candidates:
        raise ValueError("no candidates")
    ref = current if current is not None else candidates[-1]
    n_out = y.shape[1]
    coef = np.zeros_like(ref.coef) if current is None else current.coef.copy()
    noise = np.array(ref.noise_rms, dtype=float)
    lambdas = list(ref.lambdas)
    rmse = np.sqrt(np.mean((y - theta @ coef) ** 2, axis=0))
    chosen: list[int | None] = [None] * n_out
    why = ["not better on the holdout data"] * n_out    # why each output was kept
    for k, cand in enumerate(candidates):
        if cand.feature_names != ref.feature_names or cand.coef.shape != coef.shape:
            why = [f"candidate {k}: different library"] * n_out
            continue
        c = np.nan_to_num(cand.coef, nan=0.0, posinf=0.0, neginf=0.0)
        r = np.sqrt(np.mean((y - theta @ c) ** 2, axis=0))
        checks = [
            (~np.all(np.isfinite(cand.coef), axis=0), "non-finite coefficients"),
            (np.max(np.abs(c), axis=0) > max_abs_coef,
             f"coefficient exceeds bound {max_abs_coef:.3g}"),
        ]
        if probe_theta is not None and probe_limit is not None and probe_theta.size:
            checks.append((probe_ratios(c, probe_theta, probe_limit, y) > 1.0,
                           "extrapolates near the data"))
        if max_terms is not None:
            free = None if free_terms is None else free_terms[k]
            n_free = np.count_nonzero(c, axis=0) if free is None else np.asarray(free)
            checks.append((n_free > max_terms, f"more than {max_terms} terms for the window"))
        better = r < (1.0 - margin) * rmse
        for i in np.flatnonzero(better):
            failed = [msg for bad, msg in checks if bad[i]]
            if failed:
                why[i] = failed[0]
                continue
            coef[:, i] = cand.coef[:, i]
            rmse[i] = r[i]
            chosen[i] = k
            if current is None:
                noise[i] = cand.noise_rms[i]
                lambdas[i] = cand.lambdas[i]
    if current is None:
        # An output left to physics alone is as noisy as its holdout residual says.
        for i in range(n_out):
            if chosen[i] is None:
                noise[i] = max(float(rmse[i]), float(noise[i]))
    metrics = {"chosen_candidate": chosen, "rmse_composed": rmse.tolist(),
               "kept_because": {ref.output_names[i]: why[i] for i in range(n_out)
                                if chosen[i] is None}}
    if all(c is None for c in chosen):
        return None, chosen, metrics
    n = max(c.n_samples for c in candidates)
    model = SparseModel(coef, ref.feature_names, tuple(lambdas), ref.column_scale,
                        ref.target_scale, noise, n, ref.output_names)
    return model, chosen, metrics


# --------------------------------------------------------------------------- registry


def model_checksum(model: SparseModel) -> str:
    """sha256 of the canonical JSON of the model payload (floats as repr: exact)."""
    payload = json.dumps(model.to_dict(), sort_keys=True, separators=(",", ":"),
                         allow_nan=False)
    return hashlib.sha256(payload.encode("utf-8")).hexdigest()


@dataclass(frozen=True, eq=False)
class ModelRecord:
    """One accepted model version as stored."""

    version: int
    parent_version: int | None
    created_t_us: int
    model: SparseModel
    metrics: dict[str, Any] = field(default_factory=dict)
    checksum: str = ""


class RegistryError(RuntimeError):
    """A record that cannot be trusted (parse error, wrong format, checksum mismatch)."""


def _fsync_dir(path: Path) -> None:
    if os.name != "posix":
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` so that ``path`` is always either the old or the complete new file."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def _json_safe(obj: Any) -> Any:
    """Metrics to plain JSON (numpy scalars/arrays to lists, non-finite floats to None)."""
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return _json_safe(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


class ModelRegistry:
    """Versioned, persisted store of accepted models in one directory."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.quarantined: list[str] = []

    def _file(self, version: int) -> Path:
        return self.path / f"model_v{version:06d}.json"

    def _ids_on_disk(self, include_quarantined: bool) -> list[int]:
        ids = []
        for p in self.path.iterdir():
            m = _VERSION_RE.match(p.name)
            if m and (include_quarantined or p.name == m.group(0)):
                ids.append(int(m.group(1)))
        return sorted(set(ids))

    def versions(self) -> list[int]:
        """Ids of the version files present (not yet verified), ascending."""
        return self._ids_on_disk(include_quarantined=False)

    def next_version(self) -> int:
        ids = self._ids_on_disk(include_quarantined=True)
        return (ids[-1] + 1) if ids else 1

    def store(self, model: SparseModel, parent_version: int | None, metrics: dict[str, Any],
              t_us: int) -> ModelRecord:
        """Persist ``model`` as the next version and point ``latest`` at it."""
        if not np.all(np.isfinite(model.coef)):
            raise ValueError("refusing to store a model with non-finite coefficients")
        version = self.next_version()
        checksum = model_checksum(model)
        record = {"format": FORMAT, "version": version, "parent_version": parent_version,
                  "created_t_us": int(t_us), "metrics": _json_safe(metrics),
                  "checksum": checksum, "model": model.to_dict()}
        atomic_write_text(self._file(version), json.dumps(record, allow_nan=False))
        atomic_write_text(self.path / LATEST, json.dumps(
            {"format": FORMAT, "version": version, "file": self._file(version).name,
             "checksum": checksum}))
        return ModelRecord(version, parent_version, int(t_us), model, dict(metrics), checksum)

    def load(self, version: int) -> ModelRecord:
        """Read and verify one version; raises RegistryError if it cannot be trusted.

        Anything on disk may be wrong (a hand edit, bit rot, another program's file), so
        every failure of parsing or checking, whatever its exception type, is a
        RegistryError: the caller quarantines the file and never crashes on it.
        """
        path = self._file(version)
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
            return _record_from_json(raw, version, path.name)
        except RegistryError:
            raise
        except Exception as exc:   # noqa: BLE001 - any bad content is untrusted, not fatal
            raise RegistryError(f"{path.name}: unreadable ({type(exc).__name__}: {exc})"
                                ) from exc

    def _quarantine_path(self, src: Path, why: str) -> None:
        """Move a bad file aside (``*.corrupt``) with one log line saying why."""
        dst = src.with_name(src.name + ".corrupt")
        try:
            os.replace(src, dst)
            _fsync_dir(self.path)
        except OSError as exc:
            log.error("registry %s: cannot quarantine %s (%s): %s", self.path, src.name, why,
                      exc)
            return
        self.quarantined.append(dst.name)
        log.warning("registry %s: quarantined %s as %s: %s", self.path, src.name, dst.name,
                    why)

    def _quarantine(self, version: int, why: str = "") -> None:
        self._quarantine_path(self._file(version), why or "cannot be trusted")

    def load_latest(self) -> ModelRecord | None:
        """The newest intact model: the ``latest`` pointer if it verifies, else a scan.

        Corrupt version files are quarantined; leftover temporary files of an interrupted
        write are ignored (they never carry a version file's name).
        """
        pointed: int | None = None
        latest = self.path / LATEST
        if latest.exists():
            try:
                ptr = json.loads(latest.read_text(encoding="utf-8"))
                pointed = _strict_int(ptr["version"], "version", minimum=1)
            except Exception as exc:   # noqa: BLE001 - a bad pointer: scan instead
                self._quarantine_path(latest, f"bad latest pointer ({type(exc).__name__}: "
                                              f"{exc}); scanning the versions")
        if pointed is not None and self._file(pointed).exists():
            try:
                return self.load(pointed)
            except RegistryError as exc:
                self._quarantine(pointed, str(exc))
        for version in reversed(self.versions()):
            try:
                return self.load(version)
            except RegistryError as exc:
                self._quarantine(version, str(exc))
        return None


def _strict_int(value: Any, name: str, minimum: int = 0) -> int:
    """An int field of a record (not a bool, float or string), at least ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise RegistryError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return value


def _record_from_json(raw: Any, version: int, name: str) -> ModelRecord:
    """Check every field of a parsed record; RegistryError (or any exception) if bad."""
    if not isinstance(raw, dict):
        raise RegistryError(f"{name}: a record must be a JSON object, got "
                            f"{type(raw).__name__}")
    if raw.get("format") != FORMAT or _strict_int(raw.get("version"), "version") != version:
        raise RegistryError(f"{name}: wrong format or version")
    if not isinstance(raw.get("model"), dict):
        raise RegistryError(f"{name}: 'model' must be a JSON object")
    model = SparseModel.from_dict(raw["model"])
    arrays = (model.coef, model.column_scale, model.target_scale, model.noise_rms)
    if not all(np.all(np.isfinite(a)) for a in arrays) or \
            not all(math.isfinite(v) for v in model.lambdas):
        raise RegistryError(f"{name}: non-finite coefficients or scales")
    if not all(isinstance(n, str) for n in model.feature_names + model.output_names):
        raise RegistryError(f"{name}: feature and output names must be strings")
    checksum = raw.get("checksum")
    if not isinstance(checksum, str) or checksum != model_checksum(model):
        raise RegistryError(f"{name}: checksum mismatch")
    parent = raw.get("parent_version")
    if parent is not None:
        parent = _strict_int(parent, "parent_version", minimum=1)
        if parent >= version:
            raise RegistryError(f"{name}: parent_version {parent} not older than {version}")
    created = _strict_int(raw.get("created_t_us"), "created_t_us")
    metrics = raw.get("metrics")
    if metrics is not None and not isinstance(metrics, dict):
        raise RegistryError(f"{name}: 'metrics' must be a JSON object")
    return ModelRecord(version, parent, created, model, metrics or {}, checksum)
