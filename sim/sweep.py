"""Settings by dotted name, as the study's command line writes them, and sweeps over them.

    python -m sim.experiment --sweep servo.position_p_gain=400,800,1600
    python -m sim.experiment --task-set servo=sysid_p --sweep servo.latency_ticks=0,1
    python -m sim.experiment --sweep servo.current_noise=x0,x1,x3 demos=20,50,100   # two sweeps
    python -m sim.experiment --config-set model.hidden_dim=16 train.val_every=10
    python -m sim.trace --runtime-set temporal_ensemble=false n_action_steps=10 --runs ...

A FIELD is a path of dataclass fields into a frozen config: `servo.current_noise` is the
`current_noise` of the task config's `servo`; a bare servo field (`position_p_gain`, as sim.cue
writes it) means `servo.<field>`. A VALUE is parsed by the type of the value it replaces:

* a number (`400`, `0.5`), or `xK`: K times the value it replaces (`x0`, `x3`: current noise ×0 /
  ×3). A per-joint field (a tuple of 7) takes one number for every joint or `xK` for each;
* `true` / `false` for a flag; a preset name for `servo` (sim.servo.PRESETS: `xm_motor`, the
  tasks' default, or `sysid_p`, plug_insert's);
* `none` for a field that may hold None; a number for such a field that holds None now
  (`n_action_steps=10` where the chunk was played whole), read by the field's declared type;
* the config's own checks apply (`servo.latency_ticks=2` is refused: the bus model has 0 or 1).

`--runtime-set` FIELDs are the policy runtime's (actjax.config.RuntimeConfig: temporal_ensemble,
ensemble_k, n_action_steps), applied at evaluation to each run's own config (`runtime_config`).

`demos` is the study's own setting (demonstrations per dataset), not a config field: sweeps
over it (`demos=20,50,100`) and over task-config fields are what `Sweep` holds. Every swept
value is its own study point: its own datasets (the physics or the count changed), training runs
and evaluations (sim.experiment).
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Sequence
from typing import Any

from actjax.cli import UserError
from sim import servo as servo_lib
from sim.tasks import TASKS

# Sweepable settings of the study that are not config fields.
STUDY_FIELDS = ("demos",)


class SettingError(UserError, ValueError):
    """A --task-set / --config-set / --sweep that names no field or gives a value it cannot take."""


def split_assignment(text: str, option: str) -> tuple[str, str]:
    """"FIELD=VALUE" -> (FIELD, VALUE)."""
    field, sep, value = text.partition("=")
    if not sep or not field.strip() or not value.strip():
        raise SettingError(f"{option} {text!r}: write FIELD=VALUE, e.g. servo.current_noise=4 "
                           "or model.hidden_dim=32")
    return field.strip(), value.strip()


def _parse_number(text: str, old, where: str):
    """`text` as the type of `old` (int / float), or `xK` times `old`."""
    try:
        if text.lower().startswith("x"):
            new = float(text[1:]) * old
        else:
            new = float(text)
    except ValueError:
        raise SettingError(f"{where}={text}: not a number (nor xK, K times the value "
                           f"{old!r})") from None
    if isinstance(old, int):
        if new != int(new):
            raise SettingError(f"{where}={text}: the field holds whole numbers (now {old}); "
                               "give a whole number")
        return int(new)
    return new


def parse_value(text: str, old: Any, where: str, field: str = "") -> Any:
    """`text` as the kind of value `old` (of config field `field`) is (see the module docstring)."""
    if field == "servo" and dataclasses.is_dataclass(old):
        try:
            return servo_lib.preset(text)
        except servo_lib.PresetError as err:
            raise SettingError(f"{where}={text}: {err}") from None
    if isinstance(old, bool):
        if text.lower() not in ("true", "false", "1", "0"):
            raise SettingError(f"{where}={text}: give true or false")
        return text.lower() in ("true", "1")
    if isinstance(old, int | float):
        return _parse_number(text, old, where)
    if isinstance(old, tuple) and old and all(isinstance(v, int | float) and not isinstance(v, bool)
                                              for v in old):
        return tuple(_parse_number(text, v, where) for v in old)  # one value for every joint
    if isinstance(old, str) or old is None:
        return None if text.lower() == "none" else text
    raise SettingError(f"{where}: a {type(old).__name__} ({old!r}) cannot be set from the command "
                       "line; pick a number, flag, per-joint tuple or servo preset field")


def _fields(obj) -> list[str]:
    return [f.name for f in dataclasses.fields(obj)]


def _optional_number(obj, field: str):
    """The number type (int / float) that an `X | None` field `field` of dataclass `obj` declares,
    or None: such a field holding None tells by its value neither that it takes numbers nor which."""
    declared = typing.get_type_hints(type(obj)).get(field)
    kinds = [t for t in typing.get_args(declared) if t in (int, float)]
    return kinds[0] if len(kinds) == 1 and type(None) in typing.get_args(declared) else None


def _parse_optional(text: str, kind: type, where: str):
    """`text` as None (`none`) or a `kind` number for a field that holds None now (xK has no
    value to multiply)."""
    if text.lower() == "none":
        return None
    if text.lower().startswith("x"):
        raise SettingError(f"{where}={text}: the field holds None now, so there is nothing to "
                           f"multiply; give a number or none")
    return _parse_number(text, kind(0), where)


def assign(obj, path: str, text: str, *, what: str):
    """Frozen dataclass `obj` with the field at dotted `path` set from `text` (checked by the
    config's own __post_init__)."""
    head, _, rest = path.partition(".")
    if head not in _fields(obj):
        preset = f", preset {servo_lib.preset_name(obj)}" if isinstance(
            obj, servo_lib.ServoConfig | servo_lib.MotorServoConfig) else ""
        hint = (" (the motor model's fields, e.g. position_p_gain, come with --task-set "
                "servo=xm_motor)" if isinstance(obj, servo_lib.ServoConfig) else
                " (the P law's fields, e.g. kp, come with --task-set servo=sysid_p)"
                if isinstance(obj, servo_lib.MotorServoConfig) else "")
        raise SettingError(f"{what}: {type(obj).__name__}{preset} has no field {head!r}; its "
                           f"fields: {', '.join(_fields(obj))}{hint}")
    old = getattr(obj, head)
    if rest:
        if not dataclasses.is_dataclass(old):
            raise SettingError(f"{what}: {head} is a {type(old).__name__}, not a section with "
                               f"fields (drop .{rest})")
        new = assign(old, rest, text, what=what)
    elif old is None and (kind := _optional_number(obj, head)) is not None:
        new = _parse_optional(text, kind, what)
    else:
        new = parse_value(text, old, what, head)
    try:
        return dataclasses.replace(obj, **{head: new})
    except (ValueError, TypeError) as err:
        raise SettingError(f"{what}: {err}") from None


def task_path(task_name: str, field: str) -> str:
    """The dotted path of `field` in the task config: a bare servo field means servo.<field>."""
    default = TASKS[task_name].default_config()
    head = field.split(".")[0]
    if head not in _fields(default) and head in {f for law in servo_lib.PRESETS.values()
                                                 for f in _fields(law)}:
        return f"servo.{field}"
    return field


def task_config(task_name: str, assignments=(), base=None):
    """The task config of `task_name` (from `base`, default its default config) with every
    (FIELD, VALUE) of `assignments` applied in order."""
    config = TASKS[task_name].default_config() if base is None else base
    for field, value in assignments:
        config = assign(config, task_path(task_name, field), value,
                        what=f"{task_name} {field}={value}")
    return config


def run_config(config, assignments=()):
    """An actjax Config with every (FIELD, VALUE) of `assignments` applied (`model.hidden_dim`,
    `train.val_every`, ...)."""
    for field, value in assignments:
        config = assign(config, field, value, what=f"--config-set {field}={value}")
    return config


def runtime_config(config, settings: Sequence[str] = ()):
    """actjax Config `config` with its runtime (RuntimeConfig) set by every FIELD=VALUE of
    `settings` (--runtime-set), checked against the model (n_action_steps <= chunk). A setting the
    chosen mode would ignore is refused: n_action_steps with temporal ensembling (it queries
    every step), ensemble_k without it."""
    given = [split_assignment(text, "--runtime-set") for text in settings]
    for field, value in given:
        config = assign(config, f"runtime.{field}", value, what=f"--runtime-set {field}")
    named = {field.split(".")[0] for field, _ in given}
    rt = config.runtime
    if rt.temporal_ensemble and "n_action_steps" in named:
        raise SettingError("--runtime-set n_action_steps applies to chunk execution; with temporal "
                           "ensembling every step queries the policy: add temporal_ensemble=false")
    if not rt.temporal_ensemble and "ensemble_k" in named:
        raise SettingError("--runtime-set ensemble_k weighs the temporal ensemble, which "
                           "temporal_ensemble=false turns off: drop one of the two")
    return config


@dataclasses.dataclass(frozen=True)
class Sweep:
    """One swept FIELD and its VALUES as given (the labels of the figure, in order)."""

    field: str
    values: tuple[str, ...]

    @classmethod
    def parse(cls, text: str) -> Sweep:
        field, values = split_assignment(text, "--sweep")
        vals = tuple(v.strip() for v in values.split(",") if v.strip())
        if len(vals) < 2:
            raise SettingError(f"--sweep {text!r}: give at least two values, FIELD=V1,V2[,...]")
        if len(set(vals)) != len(vals):
            raise SettingError(f"--sweep {text!r}: a value is given twice")
        return cls(field, vals)

    @property
    def is_study_field(self) -> bool:
        return self.field in STUDY_FIELDS

    def check(self, tasks, base_configs: dict) -> None:
        """Refuse, before any work, a value that one of `tasks` cannot take."""
        if self.field == "demos":
            for v in self.values:
                if not v.isdigit() or int(v) < 1:
                    raise SettingError(f"--sweep demos={v}: give whole numbers of demonstrations")
            return
        for task in tasks:
            for v in self.values:
                task_config(task, [(self.field, v)], base_configs[task])

    @property
    def name(self) -> str:
        """The field as a file name: letters, digits and . _ - only."""
        return _safe(self.field)

    def slug(self, value: str) -> str:
        """A folder name for one value: FIELD-VALUE in letters, digits and . _ - only."""
        return f"{self.name}-{_safe(value)}"


def _safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "._-" else "_" for c in text)
