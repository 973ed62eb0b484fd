"""Compiled kernels of the estimators, fenced away from the readable filters (``estimation/kalman.py``,
``estimation/eso.py``).  Each module owns its packed layouts; the estimators see small typed interfaces.
Tested equal to the readable versions (``tests/test_estimation.py``)."""
