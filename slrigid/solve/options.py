"""solve layer: the options of a calibration (``SolveOptions``): LM settings, checks, the
robust loss, outlier rejection, the initial values and the restarts."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import InputError
from ..factors.robust import parse_loss


@dataclass(frozen=True, kw_only=True)
class SolveOptions:
    """Levenberg-Marquardt settings (GTSAM) and checks."""

    max_iterations: int = 100
    relative_error_tol: float = 1e-10
    absolute_error_tol: float = 1e-12
    diagonal_damping: bool = True  # Marquardt scaling: damping proportional to diag(J^T J)
    # GTSAM's lambda update: False = Nielsen's (shrinks lambda by how well the step was
    # predicted; the default), True = the fixed factor-of-10 schedule
    fixed_lambda_factor: bool = False
    pin_sigma: float = 1e-6
    check_rank: bool = True
    loss: str | None = None  # per-corner robust loss "huber:K" | "cauchy:K" [px] (factors.robust)
    reject: float | None = None  # iterative outlier rejection at this many sigmas (slrigid.driver)
    init: str = "auto"  # initial values: "auto" | "hints" | "corners" (slrigid.init.initialize)
    # corners start: radial distortion from the division model (slrigid.init.division) before
    # Zhang's closed form; False: a pinhole start (what a restart tries, slrigid.driver)
    distortion_start: bool = True
    restart: bool = True  # restart a failed / local-minimum solve (slrigid.driver)


INIT_CHOICES = ("auto", "hints", "corners")


def _field_ok(name: str, value: object) -> bool:
    """Whether ``value`` has the type the field ``name`` declares (``None`` where allowed)."""
    default = SolveOptions.__dataclass_fields__[name].default
    declared = str(SolveOptions.__dataclass_fields__[name].type)
    if value is None:
        return "None" in declared
    if isinstance(default, bool) or "bool" in declared:
        return isinstance(value, bool)
    if "int" in declared and "float" not in declared:
        return isinstance(value, int) and not isinstance(value, bool)
    if "float" in declared:
        return isinstance(value, (int, float)) and not isinstance(value, bool) \
            and math.isfinite(value)
    if "str" in declared:
        return isinstance(value, str)
    return False


def options_from_record(record: object, where: str) -> SolveOptions:
    """``SolveOptions`` from the ``inputs.options`` that ``calibration.json`` recorded, each
    value checked against its field's type and range; InputError naming ``where`` and the key.
    ``None`` values keep the default."""
    if not isinstance(record, dict):
        raise InputError(f"{where}: expected a mapping of solver options, got {type(record).__name__}")
    unknown = sorted(set(record) - set(SolveOptions.__dataclass_fields__))
    if unknown:
        raise InputError(f"{where}: {', '.join(map(str, unknown))} unknown to this slrigid version; "
                         "re-run calibrate")
    for key, value in record.items():
        if not _field_ok(key, value):
            raise InputError(f"{where}.{key}: {value!r} is not a valid value "
                             f"({SolveOptions.__dataclass_fields__[key].type})")
    if record.get("max_iterations") is not None and record["max_iterations"] < 1:
        raise InputError(f"{where}.max_iterations: must be at least 1, got {record['max_iterations']}")
    if record.get("reject") is not None and record["reject"] <= 0:
        raise InputError(f"{where}.reject: must be a positive number of sigmas, got {record['reject']}")
    if record.get("init") is not None and record["init"] not in INIT_CHOICES:
        raise InputError(f"{where}.init: {record['init']!r} is not one of {', '.join(INIT_CHOICES)}")
    if record.get("loss") is not None:
        try:
            parse_loss(record["loss"])
        except InputError as e:
            raise InputError(f"{where}.loss: {e}") from None
    return SolveOptions(**{k: v for k, v in record.items() if v is not None})
