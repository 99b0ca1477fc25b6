"""steermap-export: fit, export, convert and check steermap steering artifacts.

Subpackages, one per pipeline stage (see README.md for the dependency rule):

* :mod:`.reference` - the independent numpy reference implementation of the spec;
* :mod:`.data` - fitting inputs (:class:`StepData`, readers, features, synthetic data);
* :mod:`.fit` - the fitter (:func:`fit_artifact`, :class:`FitConfig`) and the legacy converter;
* :mod:`.lerobot` - recording, steering and evaluating LeRobot policies (``[lerobot]`` extra);
* :mod:`.sim` - the offline MuJoCo tabletop task (a LeRobot env plugin);
* :mod:`.native` - finding the native tools (the Rust ``steermap`` CLI, the wasm build);
* :mod:`.cli` - the ``steermap-export`` command.

The names below are the public API; they are imported on first use.
"""

from ._version import __version__

_PUBLIC = {
    "ExportError": ".errors",
    "StepData": ".data",
    "load_input": ".data",
    "save_input": ".data",
    "make_synthetic": ".data",
    "FitConfig": ".fit",
    "fit_artifact": ".fit",
    "write_artifact": ".fit",
    "convert_legacy": ".fit",
    "find_cli": ".native",
}

__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str):
    if name in _PUBLIC:
        import importlib

        return getattr(importlib.import_module(_PUBLIC[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
