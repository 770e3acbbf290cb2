"""PILCO moment matching: accuracy vs Monte Carlo and speed, against torchrl's ``GPWorldModel``.

Both models are fitted on the same cart-pole swing-up transitions (random forces;
GP inputs ``[x, x_dot, theta_dot, sin theta, cos theta, u]`` (6), targets the increments of the
first five (5 outputs)), then propagate the same Gaussian state-action distributions one step.
Compared, per training-set size:

- fit time;
- accuracy of the moment-matched next-state mean / covariance against Monte Carlo
  (``x ~ N(m, S)``, then ``Delta`` from each model's own GP predictive, noise included, as
  torchrl's ``uncertain_forward`` includes it), and for torchrl also against Monte Carlo of the
  botorch posterior it fitted;
- time of one moment-matching step (forward, no grad) and of one policy-optimisation-like
  gradient step (forward + backward to the input mean and covariance);
- the agreement of the two implementations when ours is conditioned on torchrl's fitted
  hyperparameters (same GP, so the moments must be identical).

Needs the ``bench`` extra (``pip install botorch``). Run from the repository root::

    OMP_NUM_THREADS=1 python examples/benchmarks/pilco_moment_matching.py \
        --sizes 250 1000 --out examples/benchmarks/results/pilco_moment_matching.md
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import statistics
import time
import warnings
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict

from torchrl_mbrl.envs import make_env
from torchrl_mbrl.pilco.gp import GPDynamics

DT = torch.float64


def collect(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` swing-up transitions, uniform random forces: inputs `[n, 6]`, targets `[n, 5]`."""
    env = make_env("mbrl/CartPoleSwingUp-v0", seed=seed)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    xs, ys = [], []
    while len(xs) < n:
        u = rng.uniform(-10.0, 10.0, size=(1,)).astype(np.float32)
        nxt, _, terminated, truncated, _ = env.step(u)
        aug, aug_next = augment(obs), augment(nxt)
        xs.append(np.concatenate([aug, u.astype(np.float64)]))
        ys.append(aug_next - aug)
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset()
    return torch.tensor(np.array(xs), dtype=DT), torch.tensor(np.array(ys), dtype=DT)


def augment(obs: np.ndarray) -> np.ndarray:
    x, x_dot, theta, theta_dot = (float(v) for v in obs)
    return np.array([x, x_dot, theta_dot, math.sin(theta), math.cos(theta)])


def test_gaussians(X: torch.Tensor, num: int, seed: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Input distributions around training states: spread 0.15 x data std, random correlations."""
    g = torch.Generator().manual_seed(seed)
    std = X.std(0)
    out = []
    for _ in range(num):
        mean = X[torch.randint(X.shape[0], (1,), generator=g)].squeeze(0)
        A = torch.randn(6, 6, generator=g, dtype=DT)
        corr = A @ A.T + 3 * torch.eye(6, dtype=DT)
        d = corr.diagonal().rsqrt()
        corr = d[:, None] * corr * d[None, :]
        out.append((mean, (0.15 * std)[:, None] * corr * (0.15 * std)[None, :]))
    return out


# ---------------------------------------------------------------- the two models' next states
def ours_next(gp: GPDynamics, mean: torch.Tensor, cov: torch.Tensor):
    """Next-state moments from GPDynamics: x' = x + Delta, noise included (as torchrl)."""
    M, S, C = gp.moment_match(mean, cov, include_noise=True)
    D = M.shape[0]
    mean_next = mean[:D] + M
    cov_next = cov[:D, :D] + S + C[:D] + C[:D].T
    return mean_next, cov_next, C


def torchrl_td(mean: torch.Tensor, cov: torch.Tensor, D: int) -> TensorDict:
    """torchrl's input format: state mean/cov, action mean/cov and ``C_xu`` with
    ``Cov[x, u] = Sigma_x C_xu``."""
    Sx = cov[:D, :D]
    return TensorDict(
        {
            ("observation", "mean"): mean[:D],
            ("observation", "var"): Sx,
            ("action", "mean"): mean[D:],
            ("action", "var"): cov[D:, D:],
            ("action", "cross_covariance"): torch.linalg.solve(Sx, cov[:D, D:]),
        },
        batch_size=[],
    )


def torchrl_next(model, mean: torch.Tensor, cov: torch.Tensor):
    td = model.uncertain_forward(torchrl_td(mean, cov, model.obs_dim))
    return td["next", "observation", "mean"], td["next", "observation", "var"]


# ---------------------------------------------------------------- Monte Carlo references
def monte_carlo(
    predict: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]],
    mean: torch.Tensor,
    cov: torch.Tensor,
    num: int,
    seed: int,
    chunk: int = 5000,
):
    """x ~ N(mean, cov); Delta_a ~ N(mu_a(x), var_a(x)) independently per output;
    returns next-state mean / cov and Cov[x, Delta]."""
    g = torch.Generator().manual_seed(seed)
    L = torch.linalg.cholesky(cov)
    xs, ds = [], []
    for _ in range(num // chunk):
        x = mean + torch.randn(chunk, mean.shape[0], generator=g, dtype=DT) @ L.T
        mu, var = predict(x)
        ds.append(mu + var.clamp_min(0).sqrt() * torch.randn(mu.shape, generator=g, dtype=DT))
        xs.append(x)
    x, d = torch.cat(xs), torch.cat(ds)
    D = d.shape[1]
    nxt = x[:, :D] + d
    nc, xc, dc = nxt - nxt.mean(0), x - x.mean(0), d - d.mean(0)
    return nxt.mean(0), nc.T @ nc / len(x), xc.T @ dc / len(x)


def errors(mean, cov, mean_mc, cov_mc) -> tuple[float, float]:
    """Max |error| of the mean in units of the MC std, of the covariance in units of
    sqrt(var_a var_b) (i.e. a correlation-scale error)."""
    sd = cov_mc.diagonal().sqrt()
    e_mean = ((mean - mean_mc).abs() / sd).max().item()
    e_cov = ((cov - cov_mc).abs() / (sd[:, None] * sd[None, :])).max().item()
    return e_mean, e_cov


def timeit_interleaved(fns: dict[str, tuple[Callable[[], object], int]]) -> dict[str, float]:
    """Median wall time of each function, calls interleaved round-robin (one warm-up each)."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for fn, _ in fns.values():
        fn()
    for r in range(max(reps for _, reps in fns.values())):
        for k, (fn, reps) in fns.items():
            if r < reps:
                t0 = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def no_grad(fn: Callable[[], object]) -> Callable[[], object]:
    def run() -> object:
        with torch.no_grad():
            return fn()

    return run


def grad_step(next_fn, mean: torch.Tensor, cov: torch.Tensor) -> Callable[[], None]:
    """Forward + backward of a scalar of the next-state moments to (mean, cov) leaves."""

    def run() -> None:
        m = mean.clone().requires_grad_(True)
        root = torch.linalg.cholesky(cov).requires_grad_(True)
        out = next_fn(m, root @ root.T)
        (out[0].sum() + out[1].diagonal().sum() + out[1].sum()).backward()

    return run


def run_size(n: int, X_all: torch.Tensor, Y_all: torch.Tensor, args: argparse.Namespace) -> dict:
    """Fit both models on the first ``n`` transitions, measure accuracy and speed."""
    from torchrl.modules.models.gp import GPWorldModel

    X, Y = X_all[:n], Y_all[:n]
    D = Y.shape[1]
    row: dict = {"n": n}
    print(f"== n = {n}: fitting torchrl GPWorldModel (botorch) ...", flush=True)
    tr = GPWorldModel(obs_dim=D, action_dim=X.shape[1] - D).to(DT)
    data = TensorDict(
        {"observation": X[:, :D], "action": X[:, D:], ("next", "observation"): X[:, :D] + Y},
        batch_size=[n],
    )
    t0 = time.perf_counter()
    tr.fit(data)
    row["fit_torchrl_s"] = time.perf_counter() - t0
    print(f"   {row['fit_torchrl_s']:.1f} s; fitting GPDynamics (full) ...", flush=True)
    t0 = time.perf_counter()
    ours = GPDynamics(max_inducing=None, seed=args.seed).fit(X, Y)
    row["fit_ours_s"] = time.perf_counter() - t0
    sparse = None
    if n > 300:
        t0 = time.perf_counter()
        sparse = GPDynamics(seed=args.seed).fit(X, Y)  # default max_inducing=300 -> FITC
        row["fit_ours_sparse_s"] = time.perf_counter() - t0
    # Ours conditioned on torchrl's fitted hyperparameters (its K carries noise + 1e-6).
    twin = GPDynamics(max_inducing=None).set_hyperparameters(
        X, Y, tr.ell, tr.alpha_sq.squeeze(-1), tr.sigma_sq_eps + 1e-6
    )
    twin.noise_var = tr.sigma_sq_eps.clone()  # torchrl adds sigma_sq_eps to Sigma_Delta

    def botorch_predict(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            post = tr.model_list.posterior(x, observation_noise=True)
        return post.mean, post.variance

    def gp_predict(gp: GPDynamics) -> Callable:
        return lambda x: gp.predict(x, include_noise=True)

    acc = {k: [] for k in ["ours", "ours_sparse", "torchrl_own", "torchrl_botorch", "xcov"]}
    agree = []
    for k, (m, S) in enumerate(test_gaussians(X, args.num_gaussians, args.seed + 1)):
        seed = args.seed + 100 + k
        mo, So, Co = ours_next(ours, m, S)
        mc = monte_carlo(gp_predict(ours), m, S, args.mc_samples, seed)
        acc["ours"].append(errors(mo, So, mc[0], mc[1]))
        # Cov[x, Delta] in units of sqrt(var x_i var Delta_a).
        _, Sd, _ = ours.moment_match(m, S, include_noise=True)
        sd_x, sd_d = S.diagonal().sqrt(), Sd.diagonal().sqrt()
        xerr = (Co - mc[2]).abs() / (sd_x[:, None] * sd_d[None, :])
        acc["xcov"].append(xerr.max().item())
        if sparse is not None:
            ms, Ss, _ = ours_next(sparse, m, S)
            mcs = monte_carlo(gp_predict(sparse), m, S, args.mc_samples, seed)
            acc["ours_sparse"].append(errors(ms, Ss, mcs[0], mcs[1]))
        with torch.no_grad():
            mt, St = torchrl_next(tr, m, S)
        mct = monte_carlo(gp_predict(twin), m, S, args.mc_samples, seed)
        acc["torchrl_own"].append(errors(mt, St, mct[0], mct[1]))
        mcb = monte_carlo(botorch_predict, m, S, args.mc_samples, seed)
        acc["torchrl_botorch"].append(errors(mt, St, mcb[0], mcb[1]))
        mw, Sw, _ = ours_next(twin, m, S)
        Sw = Sw + 1e-8 * torch.eye(D, dtype=DT)  # torchrl's final jitter
        agree.append(max((mw - mt).abs().max().item(), (Sw - St).abs().max().item()))
    row["accuracy"] = {
        k: [max(v[0] for v in vals), max(v[1] for v in vals)]
        if vals and isinstance(vals[0], tuple)
        else (max(vals) if vals else None)
        for k, vals in acc.items()
    }
    row["twin_max_abs_diff"] = max(agree)

    m, S = test_gaussians(X, 1, args.seed + 1)[0]
    print("   timing ...", flush=True)
    # Interleaved, so that both implementations see the same (shared, fluctuating) CPU load.
    fns: dict[str, tuple[Callable[[], object], int]] = {
        "mm_ours_s": (no_grad(lambda: ours_next(ours, m, S)), args.repeats),
        "mm_torchrl_s": (no_grad(lambda: torchrl_next(tr, m, S)), args.torchrl_repeats),
        "grad_ours_s": (grad_step(lambda a, b: ours_next(ours, a, b), m, S), args.repeats),
        "grad_torchrl_s": (
            grad_step(lambda a, b: torchrl_next(tr, a, b), m, S),
            args.torchrl_repeats,
        ),
    }
    if sparse is not None:
        fns["mm_ours_sparse_s"] = (no_grad(lambda: ours_next(sparse, m, S)), args.repeats)
        fns["grad_ours_sparse_s"] = (
            grad_step(lambda a, b: ours_next(sparse, a, b), m, S),
            args.repeats,
        )
    row.update(timeit_interleaved(fns))
    return row


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[250, 1000])
    p.add_argument("--mc-samples", type=int, default=200_000)
    p.add_argument("--num-gaussians", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--torchrl-repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write a markdown report here (+ .json)")
    args = p.parse_args()

    import botorch

    warnings.filterwarnings("ignore")  # botorch's input-scaling / optimizer notices
    torch.manual_seed(args.seed)
    load_start = os.getloadavg()[0]
    X_all, Y_all = collect(max(args.sizes), seed=args.seed)
    results = []
    for n in args.sizes:
        row = run_size(n, X_all, Y_all, args)
        print(json.dumps(row, indent=1), flush=True)
        results.append(row)

    meta = {
        "command": "OMP_NUM_THREADS=1 python examples/benchmarks/pilco_moment_matching.py "
        + " ".join(
            f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
            for k, v in vars(args).items()
            if v is not None
        ),
        "date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"),
        "machine": f"{platform.machine()} {cpu_model()} "
        f"({os.cpu_count()} cores visible), {platform.system()}",
        "threads": torch.get_num_threads(),
        "load": f"1-min load average {load_start:.1f} at start, {os.getloadavg()[0]:.1f} at end",
        "versions": f"python {platform.python_version()}, torch {torch.__version__}, "
        f"botorch {botorch.__version__}",
    }
    if args.out:
        with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
            json.dump({"meta": meta, "results": results}, f, indent=1)
        with open(args.out, "w") as f:
            f.write(render(meta, results, args))
        print("wrote", args.out)


def render(meta: dict, results: list[dict], args: argparse.Namespace) -> str:
    def f(x: float | None, fmt: str = ".3f") -> str:
        return "-" if x is None else format(x, fmt)

    lines = [
        "# PILCO moment matching vs torchrl `GPWorldModel`",
        "",
        f"- Command: `{meta['command']}`",
        f"- Date (UTC): {meta['date_utc']}; machine: {meta['machine']}; torch threads: "
        f"{meta['threads']}; {meta['versions']}.",
        f"- The CPU was **shared** with other jobs while this ran ({meta['load']} on "
        f"{os.cpu_count()} cores): absolute timings are inflated and noisy; the ratio between",
        "  the two implementations (timed interleaved, medians) is the robust number.",
        "- Data: cart-pole swing-up transitions under uniform random forces (seed "
        f"{args.seed}); 6 GP inputs, 5 outputs; the first n transitions for each n.",
        f"- Accuracy: {args.num_gaussians} input Gaussians around training states, Monte "
        f"Carlo with {args.mc_samples} samples (MC standard error "
        f"~{1 / math.sqrt(args.mc_samples):.4f} in these units). Mean error: max |error| / "
        "MC std; covariance error: max |error| / sqrt(var_a var_b). Next-state moments, "
        "noise included (torchrl's output).",
        "",
        "| n | model | fit (s) | MM step (s) | grad step (s) | mean err | cov err |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        a = r["accuracy"]
        lines.append(
            f"| {r['n']} | torchrl GPWorldModel | {f(r['fit_torchrl_s'], '.1f')} | "
            f"{f(r['mm_torchrl_s'])} | {f(r['grad_torchrl_s'])} | "
            f"{f(a['torchrl_own'][0], '.4f')} (own GP) / {f(a['torchrl_botorch'][0], '.4f')} "
            f"(botorch posterior) | {f(a['torchrl_own'][1], '.4f')} / "
            f"{f(a['torchrl_botorch'][1], '.4f')} |"
        )
        lines.append(
            f"| {r['n']} | GPDynamics (full) | {f(r['fit_ours_s'], '.1f')} | "
            f"{f(r['mm_ours_s'], '.4f')} | {f(r['grad_ours_s'], '.4f')} | "
            f"{f(a['ours'][0], '.4f')} | {f(a['ours'][1], '.4f')} |"
        )
        if "mm_ours_sparse_s" in r:
            lines.append(
                f"| {r['n']} | GPDynamics (FITC, 300 pseudo-inputs) | "
                f"{f(r['fit_ours_sparse_s'], '.1f')} | {f(r['mm_ours_sparse_s'], '.4f')} | "
                f"{f(r['grad_ours_sparse_s'], '.4f')} | {f(a['ours_sparse'][0], '.4f')} | "
                f"{f(a['ours_sparse'][1], '.4f')} |"
            )
    lines += ["", "Speed-up of GPDynamics (full GP, same n) over torchrl:", ""]
    for r in results:
        lines.append(
            f"- n = {r['n']}: MM step {r['mm_torchrl_s'] / r['mm_ours_s']:.0f}x, gradient step "
            f"{r['grad_torchrl_s'] / r['grad_ours_s']:.0f}x; Cov[x, Delta] error of ours "
            f"{r['accuracy']['xcov']:.4f}; ours conditioned on torchrl's hyperparameters "
            f"reproduces torchrl's moments to {r['twin_max_abs_diff']:.1e} (max abs)."
        )
    lines += [
        "",
        "Notes:",
        "",
        "- torchrl's error is given against two references. 'own GP': the GP its moment",
        "  matching assumes (its cached length scales, signal and noise variances, zero mean,",
        "  raw targets). 'botorch posterior': the model `fit` actually trained. botorch's",
        "  `SingleTaskGP` standardises the targets by default (and adds a constant mean), so",
        "  the cached hyperparameters are in standardised units while the moment matching",
        "  applies them to raw increments: where the two references disagree, torchrl's",
        "  moments describe a different GP from the one it fitted.",
        "- GPDynamics full GP, and FITC at n > 300 (its default switch), fitted by this",
        "  project's code; 'ours conditioned on torchrl's hyperparameters' checks that both",
        "  implementations compute the same moments for the same GP.",
        "- MM step: one moment-matching call (no autograd). Grad step: the same call with",
        "  autograd on, plus backward of a scalar of the next-state mean and covariance to",
        "  the input mean and covariance (what a policy-optimisation step does per time step).",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    main()
