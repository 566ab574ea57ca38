"""The closed-loop evaluation harness: environments, map recording, trials and their metrics.

It sits above the simulator (:mod:`exaug.sim`: worlds, robot, kinematics, collisions) and the
navigator (:mod:`exaug.navigation`: Algorithm 1), which know nothing of each other: a trial
(:func:`exaug.evaluation.trials.run_trial`) renders the robot's camera in the simulator, asks
a controller (the navigator, a replay or a random one) for a command and steps the simulator.

Modules: ``trials`` (settings, environments, maps, controllers, the trial loop), ``metrics``
(GA, CF, TC, SPL and traversability tracking, pure functions of a driven trajectory).
"""
