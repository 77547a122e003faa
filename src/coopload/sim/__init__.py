"""MuJoCo validation of coopload: two iiwa14 arms holding a rod (the paper's experiment).

coopload/sim/ imports coopload/core/; coopload/core/ never imports sim/. Modules:

* scene.py: the MjSpec-composed scene, the Pinocchio arm models, IK, grasp welds;
* controller.py: object computed-torque control, ``Allocator.allocate`` every tick, low-level torques;
  its per-tick arithmetic compiled in _controller.c (built at install; numpy when not built);
* observer.py: the momentum observer (eqs. 3-4);
* weld.py: the internal wrench measured from MuJoCo's grasp-weld forces;
* scenario.py: what a scenario is (``Scenario``, ``RunSpec``) and ``for_team``;
* scenarios/: the scenarios, one per file (paper, link, limits, fragile, plate, squeeze), and their
  registry (``scenarios.REGISTRY``); simulation.py: the 1 kHz loop (``Simulation``);
* observed.py: an observed run's allocation step through a streaming Session; remote.py: the same on a server;
* metrics.py, plots.py, render.py, video.py, experiment.py: outputs; coopload/cli/simulate.py: ``coopload simulate``;
* bench.py: ``measure_real_time_factor`` for benchmarks/sim_speed.py.
"""
