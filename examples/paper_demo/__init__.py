"""The DiMaS paper's speed and height protocol on a CPU: a tiny SmolVLA trained with
``lerobot-train`` on scripted demonstrations in the shipped MuJoCo tasks, steered with the
paper's solver beside controls, nulls and baselines, Holm-corrected, per-episode data kept.

An example, not part of the ``steermap-export`` package: it uses only the package's public API
and lives in the git checkout (it runs the checkout's Rust CLI and wasm build).

* ``run.py`` - the entry point: ``python examples/paper_demo/run.py [--out DIR] [--quick | --full]``;
* :mod:`.pipeline` - the stages in order, :func:`~.pipeline.run`;
* :mod:`.conditions` - every row of the table (solver, alpha, kind) as one config value each;
* :mod:`.stages` - record, fit (rows and controls), validate (Rust CLI and wasm), steer with the
  native runtime checked against the reference on every call;
* :mod:`.stats` - the table, recomputed from ``episodes.csv`` (paired t, Holm);
* :mod:`.report` - ``report.md``, the differences from the paper and the plot;
* :mod:`.tail_check` - the scripted expert alone: do the feature tails see the behaviour?
* :mod:`.envs` - the demo's tasks (lift, place), init states and observation (privileged state, or
  image + proprioception only);
* :mod:`.training_data` - scripted demonstrations with varied horizontal/vertical speed and height;
* :mod:`.train` - (re)trains a policy seed with LeRobot's own training;
* :mod:`.policy` - loads a checkpoint offline, held-out success rate;
* :mod:`.image_only` - the image-only variant's learning curve and the fixed-image control
  (does a policy use its camera?);
* ``checkpoints/seed<N>/``, ``results/`` - the shipped policies and the committed results.
"""
