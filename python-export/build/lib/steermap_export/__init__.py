"""steermap-export: fit and export steermap steering artifacts.

`steermap_export.reference` is the independent reference implementation of the
steermap artifact spec (spec/SPEC.md); the fitting tools build on it.
"""

__version__ = "0.1.0"
