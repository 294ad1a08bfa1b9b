"""Inference: the SVI phases, the forecast policy, forecasting, evaluation, diagnostics, the CLIs and the Python API
(:class:`Forecaster`)."""

__all__ = ["Forecaster", "Forecast"]


def __getattr__(name):  # the API without importing torch and Pyro for ``python -m inference.<cli> --help``
    if name in __all__:
        from inference import api

        return getattr(api, name)
    raise AttributeError(f"module 'inference' has no attribute {name!r}")
