"""Checkpoints of a run folder: the only module that touches orbax.

    runs/<config>-<timestamp>/checkpoints/<step>/{params,train_state,assets}
    runs/<config>-<timestamp>/best.json        {"step": s, "val_loss": v} of the best validation

`params` is the pure dict of the model's full state (Params and frozen BatchNorm statistics),
`train_state` holds {"step", "rng", "opt_state"} (the optimizer state as a flat dict of its leaves,
rebuilt on restore against a freshly initialised optimizer), `assets` holds the config JSON, the
NormStats JSON and the dataset meta. Orbax writes each step into a temporary folder and renames
it when complete, so a killed run never leaves a half-written step that looks finished; a step
damaged later (truncated copy, full disk) is skipped with a warning in favour of the previous one.

A run trained with `train.bf16_params` stores its matmul/conv kernels in `params` as bf16 and
their float32 masters in the optimizer state (its first leaves: precision.MasterWeightsState); a
resume restores both as stored, and `load_for_inference` reads every array as float32 (bf16 to
float32 is exact), so a Policy gets the same kind of params dict whatever the run stored.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import sys
import traceback
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import numpy as np
import orbax.checkpoint as ocp

from actjax.cli import UserError
from actjax.config import Config
from actjax.normalize import NormStats

ITEMS = ("params", "train_state", "assets")
BEST_FILE = "best.json"
CHECKPOINT_DIR = "checkpoints"


class CheckpointError(UserError, RuntimeError):
    """No usable checkpoint, or one that belongs to another config; the message says what to do."""


def checkpoint_dir(run_dir: str | Path) -> Path:
    return Path(run_dir).absolute() / CHECKPOINT_DIR


@dataclasses.dataclass
class _BestFileStep(ocp.checkpoint_managers.PreservationPolicy):
    """Preserves the step that the run's best.json names, read at every pruning decision."""

    run_dir: Path

    def should_preserve(self, checkpoints, *, context) -> list[bool]:
        best = read_best(self.run_dir)
        return [best is not None and ckpt.step == best["step"] for ckpt in checkpoints]


def make_manager(run_dir: str | Path, keep: int = 3, *, keep_steps: Sequence[int] = (),
                 read_only: bool = False) -> ocp.CheckpointManager:
    """Keeps the `keep` latest steps plus the best-validation one (metric "val_loss", lower is
    better) plus every step of `keep_steps`."""
    policies = [
        ocp.checkpoint_managers.LatestN(keep),
        ocp.checkpoint_managers.BestN(get_metric_fn=lambda m: m["val_loss"], reverse=True, n=1,
                                      keep_checkpoints_without_metrics=False),
        # BestN knows only the metrics of this process's saves (orbax writes none into the step
        # metadata), so after a resume it would prune the best step saved before it:
        # best.json, which survives the resume, keeps that step.
        _BestFileStep(Path(run_dir)),
    ]
    if keep_steps:
        policies.append(ocp.checkpoint_managers.CustomSteps([int(s) for s in keep_steps]))
    policy = ocp.checkpoint_managers.AnyPreservationPolicy(policies)
    # the options warn about read_only on construction, the manager on opening the directory
    with _quiet_read_only_notices():
        options = ocp.CheckpointManagerOptions(
            preservation_policy=policy,
            # Synchronous saves: a step is complete on disk before training moves on, so
            # best.json never names a step that a kill could lose.
            enable_async_checkpointing=False,
            create=not read_only,
            read_only=read_only,
        )
        return ocp.CheckpointManager(checkpoint_dir(run_dir), options=options, item_names=ITEMS)


@contextlib.contextmanager
def _quiet_read_only_notices():
    """Drop orbax's "read_only=True, setting ..." / "directory is read only" warnings.

    They restate the options a reader asked for, and printed on every `sim.eval` / `Policy` load
    they read like a problem. Other orbax warnings pass through.
    """
    def keep(record: logging.LogRecord) -> bool:
        msg = str(record.msg)
        return not (msg.startswith("CheckpointManagerOptions.read_only=True")
                    or msg.startswith("Given directory is read only"))

    logger = logging.getLogger("absl")
    logger.addFilter(keep)
    try:
        yield
    finally:
        logger.removeFilter(keep)


def _drop_closed_loop_callbacks() -> None:
    """Silence the leftovers of a failed orbax restore (idempotent): one error, not thousands.

    Orbax runs a restore in an event loop and closes it as soon as one array fails to read;
    tensorstore still completes the reads in flight, and each completion tries to wake the closed
    loop and is reported as an unraisable RuntimeError ("Event loop is closed"). Other reads of
    the same restore may fail too after the first failure has ended it; nothing retrieves their
    exceptions, so asyncio logs each as "Task exception was never retrieved" when the task is
    collected (whether that happens before exit is a race: under load it does). Nothing awaits
    either kind, and the restore's own error already says what is wrong, so dropping exactly
    these loses nothing; every other unraisable error and asyncio log record passes through.
    """
    previous = sys.unraisablehook
    if getattr(previous, "actjax_drops_closed_loop", False):
        return

    def hook(unraisable):
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
            return
        previous(unraisable)

    hook.actjax_drops_closed_loop = True
    sys.unraisablehook = hook
    logging.getLogger("asyncio").addFilter(_keep_unless_orbax_read_never_retrieved)


def _keep_unless_orbax_read_never_retrieved(record: logging.LogRecord) -> bool:
    """False for asyncio's report of an orbax deserialisation task whose failure nobody awaited."""
    if not str(record.msg).startswith("Task exception was never retrieved") or not record.exc_info:
        return True
    frames = traceback.extract_tb(record.exc_info[2])
    return not any(_ORBAX_SERIALIZATION in Path(frame.filename).as_posix() for frame in frames)


# Where orbax's array reads run (orbax/checkpoint/_src/serialization/serialization.py).
_ORBAX_SERIALIZATION = "orbax/checkpoint/_src/serialization/"


def _reason(err: Exception) -> str:
    """One short line for a step that could not be read (tensorstore messages run to kilobytes)."""
    text = " ".join(str(err).split(" [tensorstore_spec=")[0].split())
    return f"{type(err).__name__}: {text[:200]}{' ...' if len(text) > 200 else ''}"


def flatten_opt_state(opt_state) -> dict[str, Any]:
    """Optimizer state as {"00000": leaf, ...}: a pure dict whatever optax's node types are."""
    return {f"{i:05d}": leaf for i, leaf in enumerate(jax.tree.leaves(opt_state))}


def unflatten_opt_state(like, flat: dict[str, Any]):
    leaves, treedef = jax.tree.flatten(like)
    if len(flat) != len(leaves):
        raise CheckpointError(
            f"the checkpoint's optimizer state has {len(flat)} arrays but this optimizer has "
            f"{len(leaves)}; the optimizer settings changed (lr_backbone 0 vs > 0, grad_clip "
            "on/off, bf16_params on/off?). Resume with the run's original train settings"
        )
    return jax.tree.unflatten(treedef, [flat[k] for k in sorted(flat)])


def make_assets(config: Config, norm_stats: NormStats, dataset_meta: str | None = None) -> dict:
    out = {"config": json.loads(config.to_json()), "norm_stats": json.loads(norm_stats.to_json())}
    if dataset_meta is not None:
        out["dataset_meta"] = json.loads(dataset_meta)
    return out


def delete_after(run_dir: str | Path, step: int, keep: int = 3) -> list[int]:
    """Delete checkpoints newer than `step` (unreadable ones a resume fell back past)."""
    manager = make_manager(run_dir, keep)
    try:
        newer = [s for s in manager.all_steps() if s > step]
        for s in newer:
            manager.delete(s)
        return newer
    finally:
        manager.close()


def save(manager: ocp.CheckpointManager, step: int, *, params: dict, train_state: dict,
         assets: dict, val_loss: float | None = None) -> None:
    """Write step `step` (all processes must call it; orbax coordinates multi-host writes)."""
    manager.save(
        int(step),
        args=ocp.args.Composite(
            params=ocp.args.StandardSave(params),
            train_state=ocp.args.StandardSave(train_state),
            assets=ocp.args.JsonSave(assets),
        ),
        metrics=None if val_loss is None else {"val_loss": float(val_loss)},
        force=True,
    )
    manager.wait_until_finished()


def write_best(run_dir: str | Path, step: int, val_loss: float) -> None:
    path = Path(run_dir) / BEST_FILE
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"step": int(step), "val_loss": float(val_loss)}))
    tmp.replace(path)


def read_best(run_dir: str | Path) -> dict | None:
    path = Path(run_dir) / BEST_FILE
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        warnings.warn(f"{path} is unreadable; using the latest checkpoint instead", stacklevel=2)
        return None


def _steps(manager: ocp.CheckpointManager, run_dir: Path) -> list[int]:
    steps = sorted(manager.all_steps(), reverse=True)
    if not steps:
        raise CheckpointError(
            f"no checkpoints in {checkpoint_dir(run_dir)}; train first (python -m actjax.train) or "
            "check the run folder"
        )
    return steps


def latest_step(run_dir: str | Path) -> int | None:
    """The newest step in the run's checkpoints/ folder, or None when it has none."""
    if not checkpoint_dir(run_dir).is_dir():
        return None
    manager = make_manager(run_dir, read_only=True)
    try:
        return manager.latest_step()
    finally:
        manager.close()


def saved_config(run_dir: str | Path) -> Config | None:
    """The config of the newest checkpoint whose assets read (what a resume continues from; no
    arrays are read), or None when the run has no readable checkpoint."""
    try:
        return read_config(run_dir, prefer_best=False)
    except CheckpointError:
        return None


def read_assets(manager: ocp.CheckpointManager, step: int) -> tuple[Config, NormStats, dict]:
    restored = manager.restore(step, args=ocp.args.Composite(assets=ocp.args.JsonRestore()))
    assets = restored["assets"]
    config = Config.from_json(json.dumps(assets["config"]))
    stats = NormStats.from_json(json.dumps(assets["norm_stats"]))
    return config, stats, assets


def describe_mismatch(saved: Config, wanted: Config) -> list[str]:
    """Differences that make a checkpoint unusable for `wanted` (variant, model shape)."""
    diffs = []
    if saved.variant != wanted.variant:
        diffs.append(f"variant: checkpoint {saved.variant.value!r} vs config {wanted.variant.value!r}")
    sm, wm = json.loads(saved.to_json())["model"], json.loads(wanted.to_json())["model"]
    # Settings that don't change parameter shapes or meaning.
    for key in ("dropout", "compute_dtype", "backbone_weights", "attention"):
        sm.pop(key), wm.pop(key)
    for key in sm:
        if sm[key] != wm.get(key):
            diffs.append(f"model.{key}: checkpoint {sm[key]!r} vs config {wm.get(key)!r}")
    return diffs


def check_compatible(saved: Config, wanted: Config, where: str) -> None:
    diffs = describe_mismatch(saved, wanted)
    if diffs:
        raise CheckpointError(
            f"{where} holds a checkpoint of config {saved.name!r} that does not fit config "
            f"{wanted.name!r}: " + "; ".join(diffs) + ". Use the checkpoint's own config (Policy.load "
            "does) or train a new run"
        )


def _open_read_only(run_dir: Path, keep: int = 3) -> ocp.CheckpointManager:
    if not checkpoint_dir(run_dir).exists():
        raise CheckpointError(f"{run_dir} has no {CHECKPOINT_DIR}/ folder; is it a run folder of "
                              "python -m actjax.train?")
    return make_manager(run_dir, keep, read_only=True)


def _candidate_steps(manager: ocp.CheckpointManager, run_dir: Path, step: int | None,
                     prefer_best: bool) -> list[int]:
    """The steps to try in order: `step` alone, else the best-validation one, then newest first."""
    available = _steps(manager, run_dir)
    if step is not None:
        if int(step) not in available:
            raise CheckpointError(f"no checkpoint of step {step} in {run_dir}; it has steps "
                                  f"{sorted(available)}")
        return [int(step)]
    best = read_best(run_dir) if prefer_best else None
    first = [best["step"]] if best and best["step"] in available else []
    if best and not first:  # an evaluation "at best validation" would silently be another step
        warnings.warn(f"{run_dir}: best.json names step {best['step']}, which is not among the "
                      f"checkpoints {sorted(available)}; loading the newest instead. Restore that "
                      "step's folder under checkpoints/ to evaluate the best-validation checkpoint",
                      stacklevel=3)
    return first + [s for s in available if s not in first]


def read_config(run_dir: str | Path, step: int | None = None, *, prefer_best: bool = True
                ) -> Config:
    """The config of the checkpoint `restore(run_dir, step=step, prefer_best=prefer_best)` would
    load, without reading any array (so a caller can refuse an unusable run before loading or
    compiling anything)."""
    run_dir = Path(run_dir)
    manager = _open_read_only(run_dir)
    try:
        errors = []
        for s in _candidate_steps(manager, run_dir, step, prefer_best):
            try:
                return read_assets(manager, s)[0]
            except Exception as e:  # damaged assets: restore() falls back past them too
                errors.append(f"step {s}: {_reason(e)}")
        raise CheckpointError(f"no readable config in {run_dir}: " + "; ".join(errors) +
                              ". The files are damaged; retrain or restore them from a backup")
    finally:
        manager.close()


def restore(run_dir: str | Path, make_targets: Callable[[Config], tuple[dict, dict]], *,
            step: int | None = None, config: Config | None = None, items=("params", "train_state"),
            keep: int = 3, prefer_best: bool = True) -> tuple[int, Config, NormStats, dict]:
    """Restore a step with fallback to older steps when the newest is damaged.

    `make_targets(saved_config)` returns (abstract params, abstract train_state) pytrees of
    ShapeDtypeStructs (with shardings) to restore into. `step=None` tries the best-validation
    step (if recorded and `prefer_best`), then the others newest first (resuming wants newest). `config` given: refuse a checkpoint of
    another variant or model shape. Returns (step, saved config, norm stats, restored items).
    """
    run_dir = Path(run_dir)
    manager = _open_read_only(run_dir, keep)
    try:
        errors = []
        _drop_closed_loop_callbacks()
        for s in _candidate_steps(manager, run_dir, step, prefer_best):
            try:
                saved, stats, _ = read_assets(manager, s)
            except Exception as e:  # damaged assets: same treatment as damaged arrays
                errors.append(f"step {s}: {_reason(e)}")
                continue
            if config is not None:
                check_compatible(saved, config, str(run_dir))
            params_t, state_t = make_targets(saved)
            targets = {"params": params_t, "train_state": state_t}
            try:
                restored = manager.restore(s, args=ocp.args.Composite(
                    **{k: ocp.args.StandardRestore(targets[k]) for k in items}))
            except Exception as e:
                errors.append(f"step {s}: {_reason(e)}")
                continue
            if errors:
                warnings.warn(
                    f"checkpoint(s) unreadable in {run_dir} ({'; '.join(errors)}); fell back to "
                    f"step {s}", stacklevel=2)
            return s, saved, stats, {k: restored[k] for k in items}
        raise CheckpointError(
            f"no readable checkpoint in {run_dir}: " + "; ".join(errors) +
            ". The files are damaged; retrain or restore them from a backup"
        )
    finally:
        manager.close()


class InferenceCheckpoint(NamedTuple):
    """What `load_for_inference` read. `step` is the step restored, the one home of "which step
    was loaded": with `step=None` it is the best-validation step unless that one was missing or
    damaged and restore() fell back (with a warning) to another."""

    config: Config
    params: dict
    norm_stats: NormStats
    step: int


def load_for_inference(run_dir: str | Path, step: int | None = None, config: Config | None = None
                       ) -> InferenceCheckpoint:
    """(config, params pure dict, norm stats, step loaded) of a run; step None = best
    validation, else latest.

    Params are float32 numpy arrays on the host (Policy puts them on its device): the targets are
    the model's float32 shapes and orbax casts what was stored into them, so the bf16 kernels of a
    `train.bf16_params` run come back exactly (Policy casts them back for bf16 compute).
    """
    from actjax.model import abstract_model

    def targets(saved: Config):
        _, state = abstract_model(saved.model)
        from flax import nnx

        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        pure = nnx.to_pure_dict(state)
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=device), pure), None

    loaded, saved, stats, items = restore(run_dir, targets, step=step, config=config,
                                          items=("params",))
    return InferenceCheckpoint(saved, jax.tree.map(np.asarray, items["params"]), stats, loaded)
