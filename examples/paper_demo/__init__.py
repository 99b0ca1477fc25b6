"""End-to-end DiMaS demo on a laptop CPU: a tiny SmolVLA trained with ``lerobot-train`` on
scripted demonstrations in the shipped MuJoCo task, steered for speed and height.

An example, not part of the ``steermap-export`` package: it uses only the package's public API
and lives in the git checkout (it runs the checkout's Rust CLI and wasm build).

* ``run.py`` - the entry point: ``python examples/paper_demo/run.py [--out DIR] [--quick]``;
* :mod:`.pipeline` - the stages in order, :func:`~.pipeline.run`;
* :mod:`.stages` - record, fit, validate (Rust CLI and wasm), steer, native-vs-reference agreement;
* :mod:`.report` - ``report.md`` and the plots;
* :mod:`.envs` - the demo's tasks (lift, place) and observation (privileged state);
* :mod:`.training_data` - scripted demonstrations with varied speed and carrying height;
* :mod:`.train` - regenerates the shipped checkpoint (``checkpoint/``) with LeRobot's own training;
* :mod:`.policy` - loads the checkpoint offline, held-out success rate;
* ``checkpoint/``, ``results/`` - the shipped policy and the committed results of a full run.
"""
