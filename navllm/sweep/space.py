"""The search-space syntax of `hydra.sweeper.params`.

Each entry maps a Hydra override key to one distribution:

    model.mix_weight: float(0.0, 1.0)          # uniform float in [low, high]
    training.lr: log_float(1e-5, 1e-2)          # log-uniform float
    eval.temperature: float(0.0, 1.0, step=0.1) # floats on a grid
    policy.layers: int(1, 4)                    # integer in [low, high]
    policy.hidden: log_int(64, 1024)            # log-uniform integer
    policy.backbone: choice(resnet, vit, 'a b') # categorical (bare words are strings)

The key is written exactly as a Hydra override key: prefix it with `+` (add) or `++`
(add or override) when the config has no such key; the Optuna parameter name is the key
without the prefix. Nested mappings are flattened to dotted keys.
"""
from __future__ import annotations

import ast
import math
import re
from dataclasses import dataclass
from typing import Any, Mapping

from navllm.config_values import flatten

ACCEPTED_FORMS = (
    "float(low, high)",
    "float(low, high, step=s)",
    "log_float(low, high)",
    "int(low, high)",
    "int(low, high, step=s)",
    "log_int(low, high)",
    "choice(a, b, ...)",
)

_BARE_WORD = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")


class SearchSpaceError(ValueError):
    """A `hydra.sweeper.params` entry that is not one of the accepted forms."""


@dataclass(frozen=True)
class Dimension:
    """One searched parameter: `key` is the Hydra override key, `name` the Optuna name."""

    key: str
    kind: str  # float | log_float | int | log_int | choice
    low: float | int | None = None
    high: float | int | None = None
    step: float | int | None = None
    choices: tuple[Any, ...] = ()

    @property
    def name(self) -> str:
        return self.key.lstrip("+~")

    def suggest(self, trial) -> Any:
        """Ask the trial's sampler for this parameter's value."""
        if self.kind in {"float", "log_float"}:
            return trial.suggest_float(
                self.name, self.low, self.high, step=self.step, log=self.kind == "log_float"
            )
        if self.kind in {"int", "log_int"}:
            return trial.suggest_int(
                self.name, self.low, self.high, step=self.step or 1, log=self.kind == "log_int"
            )
        return trial.suggest_categorical(self.name, list(self.choices))

    def override(self, value: Any) -> str:
        """The Hydra override that sets this parameter to `value` in a job."""
        return f"{self.key}={format_override_value(value)}"

    def example(self) -> Any:
        """A legal value (used to validate the overrides before any trial is created)."""
        return self.choices[0] if self.kind == "choice" else self.low

    def extremes(self) -> tuple[Any, ...]:
        """The values a sampler can reach at the edges: both bounds, or every choice."""
        return tuple(self.choices) if self.kind == "choice" else (self.low, self.high)

    def describe(self) -> str:
        if self.kind == "choice":
            return f"choice({', '.join(map(repr, self.choices))})"
        step = f", step={self.step}" if self.step is not None else ""
        return f"{self.kind}({self.low}, {self.high}{step})"


def format_override_value(value: Any) -> str:
    """A Python value as the right-hand side of a Hydra override."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, int):
        return str(value)
    text = str(value)
    if _BARE_WORD.match(text):
        return text
    return quote(text)


def quote(text: str) -> str:
    """Single-quote a string for Hydra's override grammar."""
    return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"


def parse_space(params: Mapping[str, Any] | None) -> list[Dimension]:
    """Parse every entry of `hydra.sweeper.params`; raises SearchSpaceError naming the key.

    Two entries for one parameter (a flat `a.b` key and a nested `a: {b: ...}` one, as
    when a command-line override meets a sweep file): the later one wins."""
    by_name: dict[str, Dimension] = {}
    for key, spec in flatten(params or {}).items():
        dim = parse_dimension(key, spec)
        by_name.pop(dim.name, None)
        by_name[dim.name] = dim
    if not by_name:
        raise SearchSpaceError(
            "hydra.sweeper.params is empty: give at least one searched parameter, e.g. "
            "`model.mix_weight: float(0.0, 1.0)`; accepted forms: " + ", ".join(ACCEPTED_FORMS)
        )
    return list(by_name.values())


def parse_dimension(key: str, spec: Any) -> Dimension:
    def fail(why: str) -> SearchSpaceError:
        return SearchSpaceError(
            f"hydra.sweeper.params.{key}: {why} (got {spec!r}); accepted forms: "
            + ", ".join(ACCEPTED_FORMS)
        )

    if not isinstance(spec, str):
        raise fail("expected a string describing a distribution")
    try:
        node = ast.parse(spec.strip(), mode="eval").body
    except SyntaxError:
        raise fail("not a call such as float(0.0, 1.0)") from None
    if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)):
        raise fail("not a call such as float(0.0, 1.0)")
    kind = node.func.id
    if kind not in {"float", "log_float", "int", "log_int", "choice"}:
        raise fail(f"unknown distribution {kind!r}")

    def literal(arg: ast.expr) -> Any:
        if kind == "choice" and isinstance(arg, ast.Name):
            return {"true": True, "false": False, "null": None}.get(arg.id, arg.id)
        if kind == "choice" and isinstance(arg, ast.Attribute):
            return ast.unparse(arg)  # dotted bare word, e.g. a.b
        try:
            return ast.literal_eval(arg)
        except ValueError:
            raise fail(f"{ast.unparse(arg)!r} is not a literal") from None

    args = [literal(a) for a in node.args]
    kwargs = {k.arg: literal(k.value) for k in node.keywords}

    if kind == "choice":
        if kwargs:
            raise fail("choice(...) takes no keyword arguments")
        if not args:
            raise fail("choice(...) needs at least one value")
        for a in args:
            if not (a is None or isinstance(a, (bool, int, float, str))):
                raise fail(f"choice values must be numbers, strings, booleans or null, not {a!r}")
        return Dimension(key, "choice", choices=tuple(args))

    if len(args) != 2:
        raise fail(f"{kind}(...) needs exactly two bounds, low and high")
    allowed = {"step"} if kind in {"float", "int"} else set()
    extra = set(kwargs) - allowed
    if extra:
        raise fail(f"unexpected keyword(s) {sorted(extra)}")
    low, high = args
    step = kwargs.get("step")
    numbers = (low, high) + ((step,) if step is not None else ())
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in numbers):
        raise fail("bounds and step must be numbers")
    if kind in {"int", "log_int"}:
        if any(not isinstance(v, int) for v in numbers):
            raise fail(f"{kind}(...) needs integer bounds and step")
    else:
        low, high = float(low), float(high)
        step = float(step) if step is not None else None
        if not all(math.isfinite(v) for v in (low, high)):
            raise fail("bounds must be finite")
    if low > high:
        raise fail("low is greater than high")
    if kind.startswith("log_") and low <= 0:
        raise fail("log distributions need low > 0")
    if step is not None and step <= 0:
        raise fail("step must be positive")
    return Dimension(key, kind, low=low, high=high, step=step)
