"""Privileged controllers: they read the simulator's ground truth and rehearse moves on copies
of the bench (``SimPlatform.state`` / ``set_state``).

They are teachers and ceilings (the scripted ground-truth controller, the lookahead planner),
never run on a bench; a policy learns from them or is measured against them.
"""
