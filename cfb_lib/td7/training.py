"""TD7's training loop and its files (part of `cfb_lib.td7`, which re-exports every name here): saving and loading
a finished oracle (float16 weights, keyed with `oracle_key`), the runs of a `td7@<seed>` stage, `train` (resumable
from `checkpoint.pt`) and `finished_oracle`, the stored-oracle reuse.
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import Tensor
from tqdm.auto import tqdm

from cfb_lib import common
from cfb_lib.common import (EXTENDABLE_KEYS, check_not_longer, get_device, load_checkpoint,
                            save_checkpoint)
from cfb_lib.config import from_dict, to_dict
from cfb_lib.td7.agent import _NETS, TD7Agent, TD7Config
from cfb_lib.td7.lap import LAPBuffer, _check_data, data_fingerprint

_FORMAT = "cfb_lib.td7/1"
_AGENT_FORMAT = "cfb_lib.td7.agent/3"
_AGENT_FORMATS = {"cfb_lib.td7.agent/1": None, "cfb_lib.td7.agent/2": ("fixed_encoder", "actor", "critic"),
                  _AGENT_FORMAT: ("fixed_encoder", "actor", "critic")}
"""agent-file format -> the networks it holds (None: all of `_NETS`). Version 2 keeps only what `act` and
`q_values` read, 1.1 of 2.5 MB at the default size; the other networks are set from those on loading.
Version 3 stores those weights in float16 (0.54 MB; loaded back into float32 networks): the artifact store
carries 18 oracles, and the rounding's effect on the returns is measured (benchmarks/td7/td7_half_precision.py,
docs/deviations.md)."""
LOSS_NAMES = ("critic_loss", "actor_loss", "encoder_loss")
"""Loss columns of `curve.csv`, in order."""


# ------------------------------------------------------------------------------------------------
# Saving, loading, policies
# ------------------------------------------------------------------------------------------------


def _config_dict(cfg: TD7Config) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


TRAINING_CODE = ("td7",)
"""modules whose code (with what they import) a trained oracle depends on (`common.code_digest`)"""


def oracle_key(run_dir: str | Path) -> str:
    """What a finished oracle depends on: its checkpoint folder's name (settings and labelled data) and the
    digest of the training code; a stored model with this key is reused instead of retrained."""
    return f"{Path(run_dir).name}/{common.code_digest(TRAINING_CODE)}"


def _half(state: dict[str, Tensor], where: str) -> dict[str, Tensor]:
    """A state dict with its floating-point tensors rounded to float16; one that overflows float16 raises."""
    out = {}
    for name, t in state.items():
        if t.is_floating_point():
            h = t.detach().to(torch.float16)
            if not torch.isfinite(h).all() and torch.isfinite(t).all():
                raise OverflowError(f"{where}.{name}: weights beyond float16's range (max |w| "
                                    f"{t.abs().max().item():.3g}); not saved in format 3")
            t = h
        out[name] = t
    return out


def save_agent(agent: TD7Agent, path: str | Path, key: str | None = None) -> Path:
    """Save the networks that act and value (fixed encoder, actor, critic; no optimisers, no target copies)
    in float16 and the config as a plain dict, atomically. `key` (`oracle_key`) lets a later stage reuse the file
    (`agent_key`). What it loads into acts and values as the saved agent; it is not a training state."""
    state = {
        "format": _AGENT_FORMAT,
        "config": _config_dict(agent.cfg),
        "obs_dim": agent.obs_dim,
        "act_dim": agent.act_dim,
        "step": agent.step,
        "nets": {k: _half(getattr(agent, k).state_dict(), f"{path}: {k}")
                 for k in _AGENT_FORMATS[_AGENT_FORMAT]},
    }
    if key is not None:
        state["key"] = key
    return save_checkpoint(path, state)


def agent_key(path: str | Path) -> str | None:
    """The key `save_agent` recorded in an agent file; None when it has none, is missing or is unreadable."""
    try:
        state = load_checkpoint(path)
    except (OSError, ValueError, RuntimeError):
        return None
    return state.get("key") if state.get("format") in _AGENT_FORMATS else None


def load_agent(path: str | Path, device: str | torch.device | None = None) -> TD7Agent:
    """Load a `save_agent` file (weights_only) onto `device` (default: the config's device rule)."""
    state = load_checkpoint(path)
    if state.get("format") not in _AGENT_FORMATS:
        raise ValueError(f"{path}: not a TD7 agent file (format {state.get('format')!r})")
    cfg = from_dict(TD7Config, state["config"], f"{path}: config")
    agent = TD7Agent(cfg, int(state["obs_dim"]), int(state["act_dim"]), device=device)
    nets = state["nets"]
    # version 2: the current encoder and the target copies are set from the saved networks
    source = {"encoder": "fixed_encoder", "fixed_encoder_target": "fixed_encoder", "actor_target": "actor",
              "critic_target": "critic"}
    for k in _NETS:
        net = getattr(agent, k)
        own = net.state_dict()
        saved = nets[k] if k in nets else nets[source[k]]
        net.load_state_dict({n: t.to(own[n].dtype) for n, t in saved.items()})  # float16 -> float32
    agent.step = int(state["step"])
    return agent


def make_policy(agent: TD7Agent) -> Callable[[np.ndarray], np.ndarray]:
    """A numpy policy for the shared evaluation code: obs [n, obs_dim] float32 -> actions [n, act_dim]."""

    def policy(obs: np.ndarray) -> np.ndarray:
        o = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=agent.device)
        return agent.act(o.reshape(-1, agent.obs_dim)).cpu().numpy().astype(np.float32)

    return policy


# ------------------------------------------------------------------------------------------------
# The td7@<seed> stage's runs (shared by notebooks/05_td7_oracle.py and benchmarks/td7/td7_probe.py)
# ------------------------------------------------------------------------------------------------


def stage_runs(contexts: dict, train_tasks: list[str]) -> list[tuple[str, str]]:
    """(context, task) of every oracle of a td7 stage, in its order: each test context with its own task, then
    the train context with each of `train_tasks`."""
    runs = [(c.name, c.task) for c in contexts.values() if c.name != "train"]
    return runs + [("train", t) for t in train_tasks]


def labelled_arrays(ds, task: str, env_cfg) -> dict[str, np.ndarray]:
    """A dataset's transitions labelled with the reward r(s', a) of `task` (`env.reward`); episodes end by
    time limit only, so not_done = 1 everywhere and is left out."""
    arrays = {k: ds.arrays()[k] for k in ("observation", "action", "next_observation")}
    arrays["reward"] = ds.rewards(task, env_cfg.reward, env_cfg.dense_margin)  # [N]
    return arrays


def stage_run_dir(cfg: "TD7Config", context: str, task: str, arrays: dict[str, np.ndarray],
                  root: str | Path = "data/checkpoints") -> Path:
    """The checkpoint folder of one oracle, keyed on its config and its labelled data's content."""
    return common.run_dir(root, f"td7_{context}_{task}_seed{cfg.seed}", to_dict(cfg),
                          data_fingerprint(arrays))


# ------------------------------------------------------------------------------------------------
# Training
# ------------------------------------------------------------------------------------------------


def _write_curve(path: Path, curve: list[dict[str, Any]]) -> None:
    common.write_curve(path, curve, ["step", *LOSS_NAMES])


def _config_diff(saved: dict[str, Any], now: dict[str, Any]) -> list[str]:
    keys = [k for k in list(now) + [k for k in saved if k not in now] if k not in EXTENDABLE_KEYS]
    return [f"{k}: {saved.get(k, '<absent>')!r} (checkpoint) vs {now.get(k, '<absent>')!r} (now)"
            for k in keys if saved.get(k, "<absent>") != now.get(k, "<absent>")]


def _raise_if_bad(bad_step: Tensor) -> None:
    """bad_step [3]: first update at which each loss was non-finite (-1: never)."""
    bad = bad_step.tolist()
    hits = [(s, name) for s, name in zip(bad, LOSS_NAMES) if s >= 0]
    if hits:
        s, name = min(hits)
        raise FloatingPointError(f"TD7: non-finite {name} at step {s} (NaN or inf); training stopped")


def train(cfg: TD7Config, data: dict[str, np.ndarray], out_dir: str | Path, *,
          eval_fn: Callable[[TD7Agent, int], dict[str, float]] | None = None, progress: bool = True,
          stop_after: int | None = None) -> TD7Agent:
    """Train offline TD7 on `data`, resuming from `out_dir/checkpoint.pt` when it exists.

    data: 'observation' [N, obs_dim] float32, 'action' [N, act_dim] in [-1, 1], 'reward' [N],
    'next_observation' [N, obs_dim], optional 'not_done' [N] (default 1: time-limit-only episodes).
    Writes `out_dir/curve.csv` (step, losses, and the columns of `eval_fn(agent, step)`, called every
    `eval_every` updates and at the end), `out_dir/checkpoint.pt` (every `checkpoint_every` updates,
    at the end and at `stop_after`) and, once `num_steps` are done, the finished oracle `out_dir/model.pt`
    (`save_agent`, keyed with `oracle_key(out_dir)`). `stop_after=k` stops once k updates in total are done
    (to test resumption). A NaN / inf loss raises FloatingPointError naming the first bad update and loss.
    The checkpoint records the `data_fingerprint` of `data`; one made on other data is refused, never resumed.

    A `model.pt` of this folder's key with `num_steps` updates is loaded and returned untrained, with or
    without a checkpoint beside it (so it is never rewritten under a new code digest): the artifact store
    keeps only the finished model and curve of an oracle (its training state is 5x larger and left out,
    `.dvcignore`), so a restored oracle is reused; raising `num_steps` then trains afresh when there is no
    state to continue (on the machine that trained it, the checkpoint continues it). The agent returned
    after training is the saved model loaded back (float16 weights), so every path evaluates the same oracle.
    """
    out_dir = Path(out_dir)
    ckpt_path, curve_path = out_dir / "checkpoint.pt", out_dir / "curve.csv"
    model_path = out_dir / "model.pt"
    device = get_device(cfg.device)
    obs, act = _check_data(data)[:2]  # clear errors first; the buffer is built only if there is training to do
    fingerprint = {"n": obs.shape[0], "obs_dim": obs.shape[1], "act_dim": act.shape[1],
                   "sha": data_fingerprint(data)}
    curve: list[dict[str, Any]] = []
    cfg_dict = _config_dict(cfg)

    if ckpt_path.exists():
        state = load_checkpoint(ckpt_path)
        if state.get("format") != _FORMAT:
            raise ValueError(f"{ckpt_path}: not a TD7 training checkpoint (format {state.get('format')!r})")
        diff = _config_diff(state["config"], cfg_dict)
        if diff:
            raise ValueError(f"{ckpt_path} was written with a different TD7 config: " + "; ".join(diff))
        if state.get("device_type") != device.type:
            raise ValueError(f"{ckpt_path} was written on {state.get('device_type')}, this run uses "
                             f"{device.type}: generator states do not carry over between device types")
        if state.get("data") != fingerprint:
            raise ValueError(f"{ckpt_path} was trained on other data ({state.get('data')} vs {fingerprint}); it "
                             "is not resumed: train in a folder keyed on the data "
                             "(common.run_dir(..., td7.data_fingerprint(data)))")
    done = finished_oracle(cfg, out_dir, device)  # also beside its checkpoint: never re-keyed or rewritten
    if done is not None:
        return done
    buffer = LAPBuffer(data, device, cfg.alpha, cfg.min_priority)
    agent = TD7Agent(cfg, buffer.obs_dim, buffer.act_dim, device=device)
    if ckpt_path.exists():
        agent.load_state_dict(state["agent"])
        buffer.load_state_dict(state["buffer"])
        curve = list(state["curve"])
        check_not_longer(ckpt_path, agent.step, cfg.num_steps)

    def save() -> None:
        save_checkpoint(ckpt_path, {"format": _FORMAT, "config": cfg_dict, "data": fingerprint,
                                    "device_type": device.type,
                                    "agent": agent.state_dict(), "buffer": buffer.state_dict(),
                                    "curve": curve})

    end = cfg.num_steps if stop_after is None else min(cfg.num_steps, stop_after)
    bad_step = torch.full((3,), -1, dtype=torch.long, device=device)
    step_t = torch.tensor(agent.step, dtype=torch.long, device=device)
    bar = tqdm(total=cfg.num_steps, initial=agent.step, desc="TD7", disable=not progress,
               dynamic_ncols=True)
    try:
        while agent.step < end:
            losses = agent.update(buffer)  # [3] critic, actor, encoder
            step_t += 1
            step = agent.step
            nonfinite = ~torch.isfinite(losses)
            if step < cfg.policy_freq:  # no actor update yet: its loss is still the NaN placeholder
                nonfinite[1] = False
            bad_step = torch.where(nonfinite & (bad_step < 0), step_t, bad_step)
            bar.update(1)
            is_eval = eval_fn is not None and (step % cfg.eval_every == 0 or step == cfg.num_steps)
            if step % cfg.log_every == 0 or is_eval or step == cfg.num_steps:
                _raise_if_bad(bad_step)
                row: dict[str, Any] = {"step": step, **dict(zip(LOSS_NAMES, losses.tolist()))}
                if is_eval:
                    row.update({k: float(v) for k, v in eval_fn(agent, step).items()})
                curve.append(row)
                _write_curve(curve_path, curve)
                bar.set_postfix({k[:-5]: f"{v:.3g}" for k, v in row.items() if k in LOSS_NAMES})
            if step % cfg.checkpoint_every == 0 or step == end:
                _raise_if_bad(bad_step)
                save()
    finally:
        bar.close()
    _raise_if_bad(bad_step)
    if curve:
        _write_curve(curve_path, curve)
    if agent.step == cfg.num_steps:  # the oracle is its stored (float16) model, on every path
        save_agent(agent, model_path, key=oracle_key(out_dir))
        return load_agent(model_path, device=device)
    return agent


def finished_oracle(cfg: TD7Config, out_dir: str | Path, device: str | torch.device | None = None
                    ) -> TD7Agent | None:
    """The finished oracle `out_dir/model.pt` when it was written for this folder (the folder part of its
    `oracle_key`: settings and data) with this config and `cfg.num_steps` updates; None otherwise.

    One trained under other training code (the key's digest part) is still taken, with a warning, as FB
    continues its checkpoints: an oracle costs about half an hour of CPU, and whether a code change matters
    is for the user to judge from the warning (the td7 stage's metrics list such oracles)."""
    out_dir = Path(out_dir)
    path = out_dir / "model.pt"
    key, now = agent_key(path), oracle_key(out_dir)
    if key is None or key.split("/")[0] != now.split("/")[0]:
        return None
    agent = load_agent(path, device=device)
    if agent.step != cfg.num_steps or _config_diff(_config_dict(agent.cfg), _config_dict(cfg)):
        return None
    if key != now:
        warnings.warn(f"{path}: reusing an oracle trained under other training code (digest "
                      f"{key.split('/')[-1]}, now {now.split('/')[-1]}); delete the file to retrain it")
    return agent
