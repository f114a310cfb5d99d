"""MBOA against BOA on Gymnasium's Pendulum-v1 (observing the angle), with the spec docs/specs/pendulum-v1.json.

Each run is an in-process study (the optimizer and the environment directly, as ``mboa demo --workers 0``):
``--episodes`` asks and tells on ``mboa/PendulumAngle-v1`` (``mboa.client.gym.pendulum_angle_observation``),
then the theta of the run's highest episode return is re-evaluated on ``--reevaluate`` fresh episodes (start
states drawn from their own generator, the same for both algorithms of a seed). Reported: the mean and 95%
confidence interval (Student t over the seeds) of those re-evaluated returns per algorithm and of the paired
difference, beta of every MBOA ask (mean and min over the seeds), and the correlation of the model's mean
m(D, theta) (eq. 11) at ask time with the return the episode then realized.

    python -m mboa.bench.pendulum [--seeds 0,...,9] [--episodes 20] [--reevaluate 20] [--write docs/results/pendulum.md]
"""

from __future__ import annotations

import os

# One BLAS thread, set before numpy is imported (the machine has 2 cores and is shared).
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_variable] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy import stats  # noqa: E402
from tqdm import tqdm  # noqa: E402

from mboa.bench.results import print_above, write_result  # noqa: E402

SPEC = Path(__file__).resolve().parent.parent / "docs" / "specs" / "pendulum-v1.json"
REEVALUATION_STREAM = 99  # the fresh episodes' generator is default_rng([seed, 99]); the study's is [seed, 7]


@dataclass
class Run:
    algorithm: str
    seed: int
    returns: list[float] = field(default_factory=list)
    beta: list[float | None] = field(default_factory=list)
    model_mean: list[float | None] = field(default_factory=list)
    ask_seconds: list[float] = field(default_factory=list)
    best_theta: np.ndarray | None = None  # the tried theta of the highest posterior mean at the end
    reevaluated: list[float] = field(default_factory=list)
    luckiest_theta: np.ndarray | None = None  # the theta of the highest single episode return
    luckiest_reevaluated: list[float] = field(default_factory=list)
    diagnostics: object | None = None  # MBOA: the ModelDiagnostics a user gets from the study at its end

    @property
    def reevaluated_mean(self) -> float:
        return float(np.mean(self.reevaluated))

    @property
    def luckiest_mean(self) -> float:
        return float(np.mean(self.luckiest_reevaluated))


def load_spec(algorithm: str, seed: int, path: Path = SPEC):
    from mboa.client.schema import StudySpec

    data = json.loads(Path(path).read_text())
    data.update(name=f"pendulum-{algorithm}-{seed}", algorithm=algorithm, seed=seed)
    return StudySpec.model_validate(data)


def run(algorithm: str, seed: int, episodes: int, reevaluate: int, spec_path: Path = SPEC) -> Run:
    from mboa.client.gym import PENDULUM_ANGLE_ID, make_gym_env
    from mboa.client.policies import Policy
    from mboa.client.worker import run_episode
    from mboa.service.optimizer import Optimizer
    from mboa.service.optimizer.diagnostics import model_diagnostics
    from mboa.service.optimizer.mboa import episode_from

    spec = load_spec(algorithm, seed, spec_path)
    optimizer = Optimizer(spec)
    policy = Policy(spec.policy)
    env = make_gym_env(PENDULUM_ANGLE_ID, spec)
    rng = np.random.default_rng([seed, 7])
    record = Run(algorithm, seed)
    thetas, played = [], []
    for _ in range(episodes):
        suggestion = optimizer.ask()
        ret, trajectory = run_episode(env, policy, suggestion.theta, rng, spec.model.horizon)
        optimizer.tell(suggestion.key, ret, trajectory)
        thetas.append(np.asarray(suggestion.theta))
        played.append(episode_from(trajectory))
        record.returns.append(float(ret))
        record.beta.append(suggestion.info.beta)
        record.model_mean.append(suggestion.info.model_mean)
        record.ask_seconds.append(suggestion.info.seconds)
    if algorithm == "mboa":  # what GET /v1/studies/{name}/diagnostics gives for the same study
        record.diagnostics = model_diagnostics(
            spec, played, list(zip(record.model_mean, record.returns, strict=True)), record.beta, thetas
        )
    record.best_theta = recommend(optimizer)
    record.luckiest_theta = thetas[int(np.argmax(record.returns))]
    for theta, into in (
        (record.best_theta, record.reevaluated),
        (record.luckiest_theta, record.luckiest_reevaluated),
    ):
        fresh = np.random.default_rng([seed, REEVALUATION_STREAM])  # the same fresh episodes for every theta
        into.extend(
            float(run_episode(env, policy, theta, fresh, spec.model.horizon)[0]) for _ in range(reevaluate)
        )
    env.close()
    return record


def recommend(optimizer) -> np.ndarray:
    """The tried theta whose posterior mean (eq. 12, with beta * m(D, theta) for MBOA) is highest, given all the
    study's episodes: the optimizer's own estimate of its best policy. A single episode's return is a noisy
    measure on Pendulum (it depends on the start angle more than on the policy), so its maximum is not."""
    data = optimizer.data_version()
    mean, _ = data.posterior.predict(data.X, data.m_observed)
    return np.array(data.X[int(np.argmax(mean))])


def interval(values) -> tuple[float, float, float]:
    """(mean, low, high): the mean and its 95% Student-t confidence interval."""
    values = np.asarray(values, dtype=float)
    mean = float(np.mean(values))
    if len(values) < 2:
        return mean, float("nan"), float("nan")
    half = float(stats.t.ppf(0.975, len(values) - 1) * np.std(values, ddof=1) / np.sqrt(len(values)))
    return mean, mean - half, mean + half


def report(runs: dict[str, list[Run]], episodes: int, reevaluate: int) -> list[str]:
    seeds = [r.seed for r in runs["mboa"]]
    lines = [
        f"### Re-evaluated return of each run's best theta ({reevaluate} fresh episodes), {len(seeds)} seeds",
        "",
        "The best theta of a run is the tried theta of the highest posterior mean after its last episode.",
        "",
        "| algorithm | mean [95% CI] | per seed | best episode return in the study, mean | median ask [s] |",
        "|---|---|---|---|---|",
    ]
    for algorithm in ("mboa", "boa"):
        values = [r.reevaluated_mean for r in runs[algorithm]]
        mean, low, high = interval(values)
        asks = [s for r in runs[algorithm] for s in r.ask_seconds[1:]]
        lines.append(
            f"| {algorithm} | {mean:.1f} [{low:.1f}, {high:.1f}] | {', '.join(f'{v:.1f}' for v in values)} | "
            f"{np.mean([max(r.returns) for r in runs[algorithm]]):.1f} | {np.median(asks):.3f} |"
        )
    lines += [
        "",
        "The same, for the theta of each run's highest single episode return (a start near the top makes any "
        "fair policy look best):",
        "",
        "| algorithm | mean [95% CI] | per seed |",
        "|---|---|---|",
    ]
    for algorithm in ("mboa", "boa"):
        values = [r.luckiest_mean for r in runs[algorithm]]
        mean, low, high = interval(values)
        lines.append(
            f"| {algorithm} | {mean:.1f} [{low:.1f}, {high:.1f}] | {', '.join(f'{v:.1f}' for v in values)} |"
        )
    difference = [
        m.reevaluated_mean - b.reevaluated_mean for m, b in zip(runs["mboa"], runs["boa"], strict=True)
    ]
    mean, low, high = interval(difference)
    wins = sum(d > 0 for d in difference)
    lines += [
        "",
        f"Paired difference MBOA - BOA (same seed, same fresh episodes): {mean:.1f} [95% CI {low:.1f}, {high:.1f}]; "
        f"MBOA higher in {wins} of {len(difference)} seeds.",
        "",
        "### Beta of MBOA's asks, by episode (the ask of episode k has seen k - 1 episodes)",
        "",
        "| episode | " + " | ".join(str(k) for k in range(2, episodes + 1)) + " |",
        "|---|" + "---|" * (episodes - 1),
    ]
    betas = np.array([[np.nan if b is None else b for b in r.beta] for r in runs["mboa"]], dtype=float)
    lines.append("| mean | " + " | ".join(f"{v:.2f}" for v in np.nanmean(betas[:, 1:], axis=0)) + " |")
    lines.append("| min | " + " | ".join(f"{v:.2f}" for v in np.nanmin(betas[:, 1:], axis=0)) + " |")
    after = betas[:, 3:]  # the asks of episodes 4.. have seen three episodes or more
    if after.size:
        seeds_below = [r.seed for r, row in zip(runs["mboa"], after, strict=True) if np.any(row <= 0.5)]
        lines += [
            "",
            f"After three episodes (asks of episodes 4-{episodes}, {after.size} asks): beta mean "
            f"{np.nanmean(after):.2f}, min {np.nanmin(after):.2f}, {int(np.sum(after > 0.5))} of {after.size} "
            f"above 0.5; seeds with an ask at or below 0.5: {seeds_below or 'none'}.",
        ]
    lines.append("")
    pairs = np.array(
        [
            (m, ret)
            for r in runs["mboa"]
            for m, ret in zip(r.model_mean, r.returns, strict=True)
            if m is not None
        ]
    )
    per_seed = [
        np.corrcoef(
            [m for m in r.model_mean if m is not None],
            [ret for m, ret in zip(r.model_mean, r.returns, strict=True) if m is not None],
        )[0, 1]
        for r in runs["mboa"]
    ]
    lines.append(
        f"Model mean m(D, theta) at ask time against the return the episode realized, MBOA's {len(pairs)} asks: "
        f"correlation {np.corrcoef(pairs[:, 0], pairs[:, 1])[0, 1]:.2f} pooled, median over the seeds "
        f"{np.median(per_seed):.2f} (min {np.min(per_seed):.2f}); mean absolute error "
        f"{np.mean(np.abs(pairs[:, 0] - pairs[:, 1])):.1f}."
    )
    lines += diagnostics_report(runs["mboa"])
    return lines


def diagnostics_report(runs: list[Run]) -> list[str]:
    """The model diagnostics each MBOA study shows its user at its end (GET /v1/studies/{name}/diagnostics),
    per seed, and the whole reply of the first seed's."""
    lines = [
        "",
        f"### The model diagnostics a user sees (`GET /v1/studies/{{name}}/diagnostics`), after {len(runs[0].returns)} "
        "episodes",
        "",
        "Held-out one-step RMSE of the learned model (K-fold over episodes) per state dimension (angle, speed), "
        "against predicting no change; the reward model's; the correlation of m(theta) at ask time with the "
        "returns; the correlation of each episode's return with the model's prediction of it from its own first "
        "state (the model fitted without its fold); the warnings.",
        "",
        "| seed | angle RMSE (no change) | speed RMSE (no change) | reward RMSE | m-return correlation | "
        "held-out return correlation | warnings |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        d = r.diagnostics
        angle, speed = d.state_rmse
        naive_angle, naive_speed = d.no_change_rmse
        correlation = "-" if d.model_return_correlation is None else f"{d.model_return_correlation:.2f}"
        held_out = "-" if d.held_out_return_correlation is None else f"{d.held_out_return_correlation:.3f}"
        lines.append(
            f"| {r.seed} | {angle:.2e} ({naive_angle:.2e}) | {speed:.2e} ({naive_speed:.2e}) | "
            f"{d.reward_rmse:.2e} | {correlation} | {held_out} | {len(d.warnings)} |"
        )
    lines += [
        "",
        f"The reply for seed {runs[0].seed}:",
        "",
        "```json",
        runs[0].diagnostics.model_dump_json(indent=2),
        "```",
    ]
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default=",".join(map(str, range(10))))
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--reevaluate", type=int, default=20)
    parser.add_argument(
        "--spec", default=str(SPEC), help="the StudySpec (default docs/specs/pendulum-v1.json)"
    )
    parser.add_argument("--write", default=None)
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    load = os.getloadavg()
    started = time.monotonic()
    runs: dict[str, list[Run]] = {"mboa": [], "boa": []}
    # A bar of runs (seeds x algorithms) on stderr, only on a terminal (disable=None); each run's line is
    # printed above it.
    bar = tqdm(total=2 * len(seeds), desc="Pendulum-v1 studies", unit="run", disable=None)
    for seed in seeds:
        for algorithm in ("mboa", "boa"):
            bar.set_postfix_str(f"{algorithm} seed {seed}", refresh=False)
            record = run(algorithm, seed, args.episodes, args.reevaluate, Path(args.spec))
            runs[algorithm].append(record)
            betas = [f"{b:.2f}" for b in record.beta if b is not None]
            print_above(
                bar,
                f"{algorithm} seed {seed}: best episode {max(record.returns):.1f}, re-evaluated "
                f"{record.reevaluated_mean:.1f} (highest-episode theta {record.luckiest_mean:.1f}), "
                f"beta {' '.join(betas) or '-'}",
                flush=True,
            )
            bar.update()
    bar.close()
    lines = report(runs, args.episodes, args.reevaluate)
    print("\n".join(lines))
    wall = time.monotonic() - started
    import scipy

    spec_name = "docs/specs/pendulum-v1.json" if Path(args.spec) == SPEC else args.spec
    context = (
        f"In-process studies on `mboa/PendulumAngle-v1` (Pendulum-v1 observing (theta, theta_dot)) with "
        f"{spec_name}, seeds {seeds}, {args.episodes} episodes each. Wall {wall:.0f} s; "
        f"numpy {np.__version__}, scipy {scipy.__version__}, BLAS threads "
        f"{os.environ.get('OPENBLAS_NUM_THREADS')}; load average (1, 5, 15 "
        f"min) at the start {load[0]:.2f}, {load[1]:.2f}, {load[2]:.2f}, at the end "
        + ", ".join(f"{v:.2f}" for v in os.getloadavg())
        + ". The spec's choices (policy features and gain from a numpy random search of the policy family on "
        "its own start states; the model's features from Pendulum's equations; 10 rollouts and the best-theta "
        "rule checked on seeds 100-102) were made apart from the reported seeds (docs/gymnasium.md, Pendulum-v1). "
        "Beta is eq. 16 against each trial's model return from its own episode's first state, the GP fitted at "
        "that beta around beta * m(D, theta) (docs/design.md, section 5, step 3)."
    )
    if args.write:
        write_result(
            args.write,
            "Pendulum-v1: MBOA against BOA",
            "mboa.bench.pendulum",
            argv,
            context,
            "\n".join(lines),
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
