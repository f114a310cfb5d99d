"""How good MBOA's learned linear models are on each task (paper section 4: accurate on cart-pole and the
arm, partly on mountain car, poor on acrobot).

For each task: episodes of uniformly random policies in [-1, 1]^d (plus the policies below) train the
models of the task's preset (eq. 18); other episodes of other random policies are held out.

- One-step error: the RMS error of the predicted change of state on the held-out transitions, relative
  to the standard deviation of the true change (0 is perfect, 1 is no better than predicting the mean).
- Return error: for six policies (the three best of 60 random ones, by one episode each, and three
  random ones), the Monte-Carlo model return m(D, theta) (eq. 11, the preset's rollouts) against the true
  mean return of 10 real episodes; reported as |m - eta| / (spread of eta over
  the policies) and the correlation of m with eta.

    python -m mboa.bench.model_quality [--tasks cartpole,mountain_car,arm,acrobot]
        [--write docs/results/model_quality.md]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from tqdm import tqdm

from mboa.bench.results import write_result
from mboa.client.policies import Policy
from mboa.client.schema import compile_model_features
from mboa.client.worker import run_episode
from mboa.service.optimizer.mboa import episode_from
from mboa.service.optimizer.models import learn_model
from mboa.service.optimizer.rollouts import Termination, draw_common_random_numbers, model_mean
from mboa.sims import get_task, tasks

N_TRAIN, N_HELD_OUT, N_POLICIES, N_TRUE, N_CANDIDATES = 12, 6, 6, 10, 60


def run(task_name: str, seed: int) -> dict:
    task = get_task(task_name)
    spec = task.preset(name=task_name)
    policy, env = Policy(spec.policy), task.make_env()
    rng = np.random.default_rng([seed, 5])
    horizon = spec.model.horizon

    def episodes(thetas):
        return [episode_from(run_episode(env, policy, theta, rng, horizon)[1]) for theta in thetas]

    d = spec.n_params
    # Half the policies are the best of a random search (so that tasks where random policies all fail,
    # like the acrobot, still have policies whose returns differ), half are random.
    candidates = rng.uniform(-1, 1, (N_CANDIDATES, d))
    first_returns = np.array([run_episode(env, policy, th, rng, horizon)[0] for th in candidates])
    order = np.argsort(first_returns)[::-1]
    best = candidates[order[: N_POLICIES // 2]]
    policies = np.vstack([best, rng.uniform(-1, 1, (N_POLICIES - len(best), d))])
    train = episodes(rng.uniform(-1, 1, (N_TRAIN, d))) + episodes(policies)
    held_out = episodes(rng.uniform(-1, 1, (N_HELD_OUT, d)))
    transition, reward, termination_features = compile_model_features(spec)
    model = learn_model(
        train,
        transition,
        reward,
        horizon=horizon,
        horizon_reward=spec.model.horizon_reward,
        ridge=spec.model.ridge,
    )
    s = np.concatenate([e.states[:-1] for e in held_out])
    a = np.concatenate([e.actions for e in held_out])
    change = np.concatenate([e.states[1:] for e in held_out]) - s
    predicted = model.next_state(s, a) - s
    spread = change.std(axis=0)
    relative = np.sqrt(np.mean((predicted - change) ** 2, axis=0)) / np.where(spread > 0, spread, 1.0)
    termination = Termination.from_rules(termination_features, spec.model.termination)
    draws = draw_common_random_numbers(
        rng, np.array([e.states[0] for e in train]), policy, spec.model.rollouts, horizon
    )
    m = model_mean(policies, model, policy, termination, draws, spec.model.horizon_reward)
    eta = np.array(
        [np.mean([run_episode(env, policy, th, rng, horizon)[0] for _ in range(N_TRUE)]) for th in policies]
    )
    eta_spread = max(float(eta.std()), 1e-12)
    return {
        "task": task_name,
        "one_step": relative,
        "return_error": float(np.median(np.abs(m - eta)) / eta_spread),
        "correlation": float(np.corrcoef(m, eta)[0, 1]) if m.std() > 0 and eta.std() > 0 else float("nan"),
        "pairs": list(zip(m.round(1).tolist(), eta.round(1).tolist(), strict=True)),
    }


def table(results: list[dict]) -> str:
    lines = [
        "| task | one-step error per state dim (RMS / std of the change) | median abs(m - eta) / std(eta) "
        "| corr(m, eta) | (m, eta) per policy |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        per_dim = ", ".join(f"{v:.3f}" for v in r["one_step"])
        pairs = "; ".join(f"({m:.0f}, {e:.0f})" for m, e in r["pairs"])
        correlation = "undefined (m is constant)" if np.isnan(r["correlation"]) else f"{r['correlation']:.2f}"
        lines.append(f"| {r['task']} | {per_dim} | {r['return_error']:.2f} | {correlation} | {pairs} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(tasks()))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--write", default=None)
    args = parser.parse_args(argv)
    started = time.monotonic()
    # A bar of tasks on stderr, only on a terminal (disable=None).
    bar = tqdm(args.tasks.split(","), desc="learned models", unit="task", disable=None)
    results = [run(name, args.seed) for name in bar]
    text = table(results)
    context = (
        f"{N_TRAIN} random-policy episodes plus the {N_POLICIES} policies' own train the models; one-step error "
        f"on {N_HELD_OUT} held-out random-policy episodes; m from the preset's rollouts, eta the mean of "
        f"{N_TRUE} real episodes; seed {args.seed}; wall {time.monotonic() - started:.0f} s."
    )
    print(text)
    print(context)
    if args.write:
        write_result(
            args.write, "Learned model quality per task", "mboa.bench.model_quality", argv, text, context
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
