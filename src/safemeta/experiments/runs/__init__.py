"""Run directories: the config, building a learner from it, checkpoints, training, meta-testing,
logging and the report of one run.

| module | what it holds |
|---|---|
| ``config`` | ``TrainConfig`` and its sections |
| ``build`` | ``resolve_config``, ``make_family``, ``build`` (family, learner, sampler) |
| ``checkpoints`` | checkpoint files, ``load_run`` / ``load_run_state`` of a trained run |
| ``train`` | ``train`` (meta-training into a run directory, resuming) |
| ``meta_test`` | ``run_meta_test`` (``meta_test.json``) and its table |
| ``logging`` | metrics files, TensorBoard, progress lines |
| ``report`` | plots and ``report.md`` |
| ``compare`` / ``compare_rules`` | several learners (or rules) on one budget |
"""
