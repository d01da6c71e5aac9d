"""Metrics (whole-series and streamed), loop analysis (python-control), calibration of
the open parameters, figures."""
