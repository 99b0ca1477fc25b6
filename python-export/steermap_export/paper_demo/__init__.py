"""End-to-end DiMaS demo on a laptop CPU: a tiny SmolVLA trained with ``lerobot-train`` on
scripted demonstrations in the shipped MuJoCo task, steered for speed and height.

* :mod:`.envs` — the demo's tasks (lift, place) and observation (privileged state);
* :mod:`.demos` — scripted demonstrations with varied speed and carrying height;
* :mod:`.train` — regenerates the shipped checkpoint (``checkpoint/``) with LeRobot's own training;
* :mod:`.policy` — loads the checkpoint offline, held-out success rate;
* :mod:`.pipeline` — ``python -m steermap_export.paper_demo``: record, fit, validate (Rust CLI and
  wasm), native-vs-reference agreement, steered rollouts, alpha sweep, report.
"""
