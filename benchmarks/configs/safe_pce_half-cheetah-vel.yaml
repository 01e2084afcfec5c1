# issue 21: safe-pce next to safe-meta-dual, meta-cpo and maml on half-cheetah-vel (the authors' domain).
# A short budget (2 cores shared by several jobs): 30 meta-iterations x 5 tasks x 10 episodes,
# well short of the demo's 100 x 10 x 10, so no learner is converged. Few-shot test phase:
# 20 held-out tasks, 3 adaptation steps x 10 episodes, pi_k measured on 10 separate episodes,
# more rounds (to 30 episodes) until each task-step's cost interval is decided.
# Used by benchmarks/safe_pce_locomotion.py (which also runs the authors' test budget).
tasks: half-cheetah-vel
iterations: 30
tasks_per_iteration: 5
episodes_per_task: 10
test: {num_tasks: 20, steps: 3, explore_episodes: 10, eval_episodes: 10, decide: true,
       max_eval_episodes: 30}
checkpoint: {every: 5, keep: 1}
per_algo:
  safe-pce:
    adaptation: {cover_tasks: 400, cover_radius: 0.25, max_cover: 4, expert_steps: 30,
                 safe_steps: 30, value_episodes: 20, test_episodes: 400}
