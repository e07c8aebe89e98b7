"""A lossless, compact encoding of a transition dataset's arrays (the long runs' uniform sub-samples).

A uniform 1M of a 10M-step run keeps few consecutive transitions, so most rows need their own
next_observation, and float32 values compress poorly under plain deflate (35 MB per sub-sample in
`data.FILE_FORMAT`). Three lossless steps bring it to about 26 MB (measured on the k = 1 sub-sample,
`docs/exploration.md`), which is what lets both long runs' sub-samples sit in the artifact store:

* **byte planes**: each column of an array is stored as its bytes regrouped by significance (all first
  bytes, then all second bytes, ...): sign / exponent bytes of one column are alike and compress well;
* **predicted next observations**: a stored next_observation is replaced by its difference, in the
  32-bit pattern (wrap-around, zig-zag), from a linear prediction `[obs, action, 1] @ P` evaluated
  element by element in float32 (IEEE-exact, so the same on every CPU); P [7, 4] is fitted per file
  (least squares, rounded to 1e-4) and stored in it;
* **LZMA** zip members instead of deflate (`np.load` reads them; `allow_pickle=False` as always).

`encode` and `decode` are exact inverses: the decoded arrays equal the encoded ones bit for bit (test).
"""

from __future__ import annotations

import numpy as np

PLANES = "__planes"
"""suffix of an array stored as byte planes: uint8 [columns, itemsize, rows]"""
MIN_FIT_ROWS = 64
"""below this many predicted rows the predictor is the identity (copy the observation)"""


def to_planes(a: np.ndarray) -> np.ndarray:
    """[N] or [N, C] numeric array -> uint8 [C, itemsize, N]: each column's bytes grouped by position."""
    a = np.ascontiguousarray(a)
    cols = a.reshape(len(a), -1)  # [N, C]
    u = cols.view(np.uint8).reshape(len(a), cols.shape[1], a.dtype.itemsize)  # [N, C, itemsize]
    return np.ascontiguousarray(u.transpose(1, 2, 0))


def from_planes(planes: np.ndarray, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """Inverse of `to_planes`: uint8 [C, itemsize, N] -> array of `dtype` and `shape` (N first)."""
    dtype = np.dtype(dtype)
    n = shape[0]
    cols = int(np.prod(shape[1:], dtype=np.int64)) if len(shape) > 1 else 1
    if planes.dtype != np.uint8 or planes.shape != (cols, dtype.itemsize, n):
        raise ValueError(f"byte planes of shape {planes.shape} ({planes.dtype}) do not hold {shape} {dtype}")
    u = np.ascontiguousarray(planes.transpose(2, 0, 1))  # [N, C, itemsize]
    return u.view(dtype).reshape(shape)


def predict_next(observation: np.ndarray, action: np.ndarray, p: np.ndarray) -> np.ndarray:
    """[K, 4] float32 prediction `[obs, action, 1] @ p` (p [7, 4] float32), summed in a fixed order with
    float32 element-wise operations, so it is bit-identical wherever it runs (no BLAS)."""
    feats = [observation[:, i] for i in range(observation.shape[1])] + [action[:, i] for i in range(action.shape[1])]
    out = np.empty((len(observation), p.shape[1]), np.float32)
    for j in range(p.shape[1]):
        acc = np.full(len(observation), p[-1, j], np.float32)  # the constant term
        for i, f in enumerate(feats):
            acc = acc + f * p[i, j]
        out[:, j] = acc
    return out


def fit_predictor(observation: np.ndarray, action: np.ndarray, next_observation: np.ndarray) -> np.ndarray:
    """[7, 4] float32 least-squares map from [obs, action, 1] to next_obs, rounded to 1e-4 so that tiny
    BLAS differences between CPUs do not change it (and with it the file's bytes)."""
    d, a = observation.shape[1], action.shape[1]
    if len(observation) < MIN_FIT_ROWS:
        p = np.zeros((d + a + 1, d))
        p[:d, :d] = np.eye(d)
    else:
        x = np.concatenate([observation, action, np.ones((len(observation), 1), np.float32)], axis=1)
        p = np.linalg.lstsq(x.astype(np.float64), next_observation.astype(np.float64), rcond=None)[0]
    return np.round(p, 4).astype(np.float32)


def _zigzag(bits: np.ndarray) -> np.ndarray:
    """uint32 wrap-around difference -> uint32 with small magnitudes near 0 (both signs)."""
    s = bits.view(np.int32)
    return ((s << 1) ^ (s >> 31)).view(np.uint32)


def _unzigzag(z: np.ndarray) -> np.ndarray:
    return ((z >> np.uint32(1)) ^ (np.uint32(0) - (z & np.uint32(1)))).astype(np.uint32)


def encode_residual(target: np.ndarray, prediction: np.ndarray) -> np.ndarray:
    """uint32 [K, 4]: the zig-zagged 32-bit difference of the float32 patterns target - prediction."""
    return _zigzag(target.view(np.uint32) - prediction.view(np.uint32))


def decode_residual(residual: np.ndarray, prediction: np.ndarray) -> np.ndarray:
    """float32 [K, 4]: the target that `encode_residual` was given."""
    return (prediction.view(np.uint32) + _unzigzag(residual)).view(np.float32)


def encode(arrays: dict[str, np.ndarray], tail_index: np.ndarray, tail_next: np.ndarray) -> dict[str, np.ndarray]:
    """The compact entries for a dataset's arrays (observation [N, 4], action [N, 2], ...) and its packed
    next observations (`data.pack_next_observation`: tail_index [K], tail_next [K, 4])."""
    obs, act = arrays["observation"][tail_index], arrays["action"][tail_index]  # [K, 4], [K, 2]
    p = fit_predictor(obs, act, tail_next)
    out: dict[str, np.ndarray] = {}
    for k, v in arrays.items():
        out[k + PLANES] = to_planes(v)
        out[k + "__shape"] = np.array(v.shape, np.int64)
        out[k + "__dtype"] = np.array(v.dtype.str)
    out["tail_index" + PLANES] = to_planes(np.diff(tail_index, prepend=0).astype(np.int64))
    out["tail_predictor"] = p
    out["tail_residual" + PLANES] = to_planes(encode_residual(tail_next, predict_next(obs, act, p)))
    return out


def decode(entries: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Inverse of `encode`: (arrays, tail_index [K], tail_next [K, 4]); a malformed entry raises ValueError."""
    arrays = {}
    for key in [k[: -len(PLANES)] for k in entries if k.endswith(PLANES)]:
        if key in ("tail_index", "tail_residual"):
            continue
        for part in ("__shape", "__dtype"):
            if key + part not in entries:
                raise ValueError(f"entry {key}{part} is missing")
        shape = tuple(int(s) for s in entries[key + "__shape"])
        arrays[key] = from_planes(entries[key + PLANES], np.dtype(str(entries[key + "__dtype"])), shape)
    for k in ("tail_index" + PLANES, "tail_residual" + PLANES, "tail_predictor", "observation" + PLANES, "action" + PLANES):
        if k not in entries:
            raise ValueError(f"entry {k} is missing")
    steps = entries["tail_index" + PLANES]
    tail_index = np.cumsum(from_planes(steps, np.int64, (steps.shape[-1],)))
    p = entries["tail_predictor"]
    obs, act = arrays["observation"], arrays["action"]
    if p.dtype != np.float32 or p.shape != (obs.shape[1] + act.shape[1] + 1, obs.shape[1]) or not np.isfinite(p).all():
        raise ValueError(f"tail_predictor has shape {p.shape} ({p.dtype}), expected finite float32 "
                         f"{(obs.shape[1] + act.shape[1] + 1, obs.shape[1])}")
    if len(tail_index) and (tail_index.min() < 0 or tail_index.max() >= len(obs)):
        raise ValueError(f"tail_index points outside the {len(obs)} rows")
    residual = from_planes(entries["tail_residual" + PLANES], np.uint32, (len(tail_index), obs.shape[1]))
    tail_next = decode_residual(residual, predict_next(obs[tail_index], act[tail_index], p))
    return arrays, tail_index, tail_next
