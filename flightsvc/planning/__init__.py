"""Planners that turn a task into references for the controller (pure: no I/O, no clock).

* :mod:`.cooperative` -- the ESO aerial-manipulator paper's cooperative planner (Sec. VI): P-P mode (CLIK,
  eq. 67-69) and E-P mode (the QP of eq. 70-72 on OSQP), with the constraint conversion of Lemma 2.
"""

from .cooperative import K_C, TABLE_II, W_U, CooperativePlanner, PlanStep, ep_closed_form, velocity_bounds

__all__ = ["K_C", "TABLE_II", "W_U", "CooperativePlanner", "PlanStep", "ep_closed_form", "velocity_bounds"]
