"""api layer: slrigid calibrates camera rigs described as kinematic trees, solved with GTSAM.

Python API::

    import slrigid
    setup = slrigid.load_setup("data/stereo_pair/setup.yaml")
    obs = slrigid.load_observations("data/stereo_pair/observations.json", setup)
    result = slrigid.calibrate(setup, obs)
    result.to_dict()            # the content of calibration.json

Conventions: docs/conventions.md.
"""

from .errors import ConfigError, InputError, SlrigidError, SolveError, UndeterminedError

__version__ = "0.1.0"


def _map_factors_in_a_checkout() -> None:
    """Installed, ``slrigid.factors`` sits in the package (pyproject maps it from the
    top-level ``factors/``). Imported straight from a source checkout (``python -m
    slrigid.cli`` or ``python -m bench`` at the repository root), make the same mapping."""
    import os

    here = os.path.dirname(os.path.abspath(__file__))
    top = os.path.dirname(here)
    if not os.path.isdir(os.path.join(here, "factors")) and os.path.isfile(
        os.path.join(top, "factors", "__init__.py")
    ):
        __path__.append(top)


_map_factors_in_a_checkout()


def load_setup(path):
    """Read a ``setup.yaml`` (format ``slrigid-setup/1``)."""
    from .io.readers import load_setup as _f

    return _f(path)


def load_observations(path, setup=None):
    """Read an ``observations.json`` (format ``slrigid-observations/1``), checked against setup."""
    from .io.readers import load_observations as _f

    return _f(path, setup)


def calibrate(setup, observations, variant=None, **options):
    """Solve a rig (``slrigid.driver.calibrate``); returns a
    :class:`slrigid.analysis.uncertainty.Calibration`: the result with ``uncertainty()`` and
    a ``to_dict()`` that is calibration.json. With noisy measured poses or an ``estimate``
    noise level, the noise levels are estimated with it (``slrigid.analysis.vce``)."""
    from .analysis.uncertainty import Calibration
    from .analysis.vce import fit_noise, needs_noise_fit
    from .driver import calibrate as _f

    if needs_noise_fit(setup.with_variant(variant)):  # noisy measured poses, 'estimate'
        return Calibration.of(fit_noise(setup, observations, variant, **options).result)
    return Calibration.of(_f(setup, observations, variant=variant, **options))


def consistency(setup, observations, variant=None, **options):
    """Calibrate two disjoint halves of the configurations and compare what they share
    (``slrigid.analysis.consistency``): per quantity z, overall mean z^2, the chi^2 test and
    a verdict; ``split="even-odd" | "random"``, ``seed``, ``options`` (SolveOptions)."""
    from .analysis.consistency import consistency as _f

    return _f(setup, observations, variant, **options)


def calibration_dict(result, sigma=None):
    """The content of calibration.json for a result of :func:`calibrate`, uncertainty block
    included (``sigma`` [px]: the corner noise, estimated from the residuals when None)."""
    from .analysis.uncertainty import calibration_dict as _f

    return _f(result, sigma)


__all__ = [
    "ConfigError",
    "InputError",
    "SlrigidError",
    "SolveError",
    "UndeterminedError",
    "calibrate",
    "calibration_dict",
    "consistency",
    "load_observations",
    "load_setup",
]
