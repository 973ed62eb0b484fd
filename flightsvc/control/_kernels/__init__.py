"""Compiled kernels of the control laws, fenced away from the laws people read.

Each module here is the fast twin of a readable law (``control/pid.py``, ``control/lqr.py``): the same
arithmetic as numba kernels over one packed float64 vector, behind a small class that owns the vector and
exposes named values.  The packed offsets are private to the module that defines them; the controllers only
see the class.  ``tests/test_control_step_identity.py`` checks every kernel against its readable law.
"""
