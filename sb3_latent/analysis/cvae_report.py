"""``sb3-latent analyze cvae``: does a CVAE's latent box decode into the data's support?

PLAS's only guard against out-of-data actions is its decoder: every latent z in the box
``[-max_latent_action, max_latent_action]^L`` should decode to an action the data holds near the
state (Zhou et al. 2020, https://arxiv.org/abs/2011.07213). A decoder that blends the modes of a
mixture, or extrapolates at the box's corners, hands TD3 actions the critic was never fitted on.
The report measures, on the dataset's (observation, scaled action) pairs:

- **reconstruction**: RMSE of ``D(s, clip(mu(s, a)))`` (the latents the stock critic learns on)
  per action dimension, beside that dimension's std; a ratio near 1 is no better than the mean;
- **KL** per latent dimension, ``KL(q(z | s, a) || N(0, I))`` in nats; a dimension is *in use*
  when its mean KL exceeds 0.01 nats, or when the variance of its encoder mean over the data does
  (the active-units count of Burda et al. 2016);
- **beyond the bound**: the share of encoder-mean components with ``|mu| > max_latent_action``;
- **box decodes**: at held-out data states s, decodes of uniform draws in the box and of its
  corners, and the same draws after one re-encoding (``D(s, mu(s, D(s, z)))``). Each decode â
  is scored by its *support distance*: the RMS-per-dimension distance from â to the nearest
  action among the ``k_neighbours`` data states nearest to s (z-scored observations), divided
  by the RMS of the per-dimension action std. The dataset's own actions at the same held-out
  states, scored the same way, give the floor: what an action the data does hold scores.

The support distance is a ratio to the action's whole spread: 1 means the decode is as far from
every action taken at similar states as the actions are spread over the whole dataset.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_latent.models.cvae import ConditionalVAE
from sb3_latent.plas.decoding import MAX_LATENT_ACTION

CVAE_REPORT_JSON = "cvae_report.json"
CVAE_REPORT_PNG = "cvae_report.png"

#: KL per latent dimension (nats), and variance of its encoder mean, above which it counts as in use
ACTIVE_THRESHOLD = 0.01
#: support distance (action stds) beyond which a decode counts as off the data's support
OFF_SUPPORT = 0.5
#: share of box decodes (uniform draws or corners) off the support above which PLAS warns
OFF_SUPPORT_SHARE_THRESHOLD = 0.1
#: mean reconstruction RMSE / action std above which PLAS warns (see ``cvae_warning``)
RECON_RATIO_THRESHOLD = 0.8


@dataclass
class CVAEReport:
    """What :func:`cvae_report` measured (``to_dict`` gives the JSON file's content)."""

    n_samples: int
    n_states: int
    latent_dim: int
    max_latent_action: float
    action_std: list[float]
    recon_rmse: list[float]
    recon_ratio: list[float]
    kl_per_dim: list[float]
    mu_var_per_dim: list[float]
    kl_total: float
    active_dims_kl: int
    active_dims_var: int
    beyond_bound_share: float
    beyond_bound_any_share: float
    #: support distance summaries: "data", "uniform", "corners", "reencoded" -> {"median", "p90", "mean"}
    support: dict[str, dict[str, float]]
    reencode_drift: float
    samples: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    @property
    def mean_recon_ratio(self) -> float:
        return float(np.mean(self.recon_ratio))

    @property
    def off_support_share(self) -> float:
        """Share of box decodes (uniform draws or corners, whichever is larger) off the support."""
        return max(self.support["uniform"]["off_support"], self.support["corners"]["off_support"])

    @property
    def excess_off_support_share(self) -> float:
        """:attr:`off_support_share` above the data's own actions' share: the floor of the measure, since
        a behaviour policy's sampled actions lie off the actions of nearby states too (12 % on Walker2d
        medium-expert, 0 on the one-mode test data)."""
        return self.off_support_share - self.support["data"]["off_support"]

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out.pop("samples")
        out.update(
            mean_recon_ratio=self.mean_recon_ratio,
            off_support_share=self.off_support_share,
            excess_off_support_share=self.excess_off_support_share,
        )
        return out


def _summary(x: np.ndarray) -> dict[str, float]:
    return {
        "median": float(np.median(x)),
        "p90": float(np.quantile(x, 0.9)),
        "mean": float(np.mean(x)),
        "off_support": float(np.mean(x > OFF_SUPPORT)),
    }


def _chunked(fn: Any, *tensors: th.Tensor, size: int = 16_384) -> th.Tensor:
    return th.cat([fn(*(t[i : i + size] for t in tensors)) for i in range(0, tensors[0].shape[0], size)])


def _split(n: int, n_states: int, n_samples: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Disjoint rows: the held-out query states (at most half the data), then the measured set."""
    if n < 4:
        raise ValueError(f"a CVAE report needs at least 4 transitions, got {n}")
    order = rng.permutation(n)
    m = min(n_states, n // 2)
    return order[:m], order[m : m + n_samples]


def _fit_measures(cvae: ConditionalVAE, obs: th.Tensor, act: th.Tensor, b: float) -> dict[str, th.Tensor]:
    """Reconstruction RMSE from the clipped encoder means (the latents the stock critic learns on), KL per
    latent dimension in nats, the variance of each encoder mean over the data, and the means themselves."""
    mean, sigma = _chunked(lambda o, a: th.cat(cvae.encode(o, a), 1), obs, act).split(cvae.latent_dim, 1)
    recon = _chunked(cvae.decode, obs, mean.clamp(-b, b))
    rmse = (recon - act).pow(2).mean(0).sqrt()
    kl = 0.5 * (mean.pow(2) + sigma.pow(2) - 1 - 2 * sigma.log()).mean(0)
    return {"mean": mean, "rmse": rmse, "kl": kl, "mu_var": mean.var(0)}


def _box_decodes(
    cvae: ConditionalVAE, obs: th.Tensor, act: th.Tensor, q_obs: th.Tensor, q_act: th.Tensor, b: float,
    n_draws: int, k_neighbours: int, seed: int,
) -> tuple[dict[str, th.Tensor], th.Tensor]:  # fmt: skip
    """Support distances at the query states of the data's own actions, uniform box draws, corners and
    re-encoded draws (name -> (m * d,)), and the re-encoding's drift, both in action stds."""
    m, latent_dim = len(q_obs), cvae.latent_dim
    spread = float(act.std(0).clamp_min(1e-6).pow(2).mean().sqrt())
    # the nearest action among the k nearest measured states, in z-scored observations
    o_mean, o_std = obs.mean(0), obs.std(0).clamp_min(1e-6)
    ref_z = (obs - o_mean) / o_std
    k = min(k_neighbours, len(obs))
    neighbours = _chunked(lambda x: th.cdist((x - o_mean) / o_std, ref_z).topk(k, largest=False).indices, q_obs)
    neighbour_actions = act[neighbours]  # (m, k, act_dim)

    def support(decoded: th.Tensor) -> th.Tensor:
        """(m, d, act_dim) decodes at the query states -> (m * d,) support distances."""
        d = th.cdist(decoded, neighbour_actions).min(-1).values
        return (d / math.sqrt(act.shape[1]) / spread).flatten()

    def decode(z: th.Tensor) -> th.Tensor:
        """(m, d, L) latents -> (m, d, act_dim) decodes at the query states."""
        d = z.shape[1]
        flat_obs = q_obs.repeat_interleave(d, 0)
        return cvae.decode(flat_obs, z.reshape(m * d, -1)).reshape(m, d, -1)

    gen = th.Generator(device="cpu").manual_seed(seed)
    uniform = ((th.rand(m, n_draws, latent_dim, generator=gen) * 2 - 1) * b).to(act.device)
    corners = ((th.randint(0, 2, (m, n_draws, latent_dim), generator=gen) * 2 - 1) * b).float().to(act.device)
    decoded = decode(uniform)
    flat_obs = q_obs.repeat_interleave(n_draws, 0)
    z_again = cvae.encode_mean(flat_obs, decoded.reshape(m * n_draws, -1)).clamp(-b, b)
    reencoded = decode(z_again.reshape(m, n_draws, -1))
    distances = {
        "data": support(q_act[:, None]),
        "uniform": support(decoded),
        "corners": support(decode(corners)),
        "reencoded": support(reencoded),
    }
    return distances, (reencoded - decoded).pow(2).mean(-1).sqrt().mean() / spread


@th.no_grad()
def cvae_report(
    cvae: ConditionalVAE,
    observations: np.ndarray,
    actions: np.ndarray,
    max_latent_action: float = MAX_LATENT_ACTION,
    n_samples: int = 20_000,
    n_states: int = 1_000,
    n_draws: int = 32,
    k_neighbours: int = 10,
    seed: int = 0,
) -> CVAEReport:
    """Measure ``cvae`` on a dataset's observations (N, obs_dim) and *scaled* actions (N, act_dim).

    :param max_latent_action: The latent box's bound PLAS uses.
    :param n_samples: Data points (a random subset) for reconstruction, KL and the neighbour search.
    :param n_states: Held-out states at which the box is decoded (disjoint from the neighbour set).
    :param n_draws: Uniform draws, and corners, per state.
    :param k_neighbours: Data states searched for the nearest action of each decode.
    """
    device = next(cvae.parameters()).device
    obs_all = np.asarray(observations, dtype=np.float32).reshape(len(observations), -1)
    act_all = np.asarray(actions, dtype=np.float32).reshape(len(actions), -1)
    query, ref = _split(len(obs_all), n_states, n_samples, np.random.default_rng(seed))
    obs, act = th.as_tensor(obs_all[ref], device=device), th.as_tensor(act_all[ref], device=device)
    q_obs, q_act = th.as_tensor(obs_all[query], device=device), th.as_tensor(act_all[query], device=device)
    b, std = float(max_latent_action), act.std(0).clamp_min(1e-6)

    fit = _fit_measures(cvae, obs, act, b)
    distances, drift = _box_decodes(cvae, obs, act, q_obs, q_act, b, n_draws, k_neighbours, seed)

    mean, rmse, kl, mu_var = fit["mean"], fit["rmse"], fit["kl"], fit["mu_var"]
    beyond = mean.abs() > b
    samples = {name: d.cpu().numpy() for name, d in distances.items()}
    samples["abs_mu_over_bound"] = (mean.abs() / b).flatten().cpu().numpy()
    return CVAEReport(
        n_samples=len(ref),
        n_states=len(query),
        latent_dim=cvae.latent_dim,
        max_latent_action=b,
        action_std=std.tolist(),
        recon_rmse=rmse.tolist(),
        recon_ratio=(rmse / std).tolist(),
        kl_per_dim=kl.tolist(),
        mu_var_per_dim=mu_var.tolist(),
        kl_total=float(kl.sum()),
        active_dims_kl=int((kl > ACTIVE_THRESHOLD).sum()),
        active_dims_var=int((mu_var > ACTIVE_THRESHOLD).sum()),
        beyond_bound_share=float(beyond.float().mean()),
        beyond_bound_any_share=float(beyond.any(1).float().mean()),
        support={name: _summary(d) for name, d in samples.items() if name in distances},
        reencode_drift=float(drift),
        samples=samples,
    )


def cvae_warning(report: CVAEReport) -> str | None:
    """One line when the CVAE fails a threshold, else None.

    The thresholds are read off the report's figures on data with a known answer
    (tests/test_cvae_report.py; 2-d actions, 64-64 CVAEs): off-support shares (decodes farther
    than 0.5 action stds from every action of the 10 nearest data states) of the uniform box
    draws are 0.00 for one-mode data, 0.06 for a two-mode mixture fitted for 1,500 steps (its
    only misses lie between the modes), 0.14 for the same mixture after 200 steps and 1.00 for a
    posterior-collapsed fit (KL weight 5: every decode is the mixture's mean, between the modes);
    the data's own actions score 0.00. 0.1 separates the fitted mixture from the undertrained one.
    It is read above the data's own share (:attr:`CVAEReport.excess_off_support_share`): on logged
    data the behaviour's own sampled actions lie off the support too (12 % on Walker2d
    medium-expert, where a CVAE's box decodes scored 9-11 %).
    A reconstruction RMSE of 0.8 action stds explains only 1 - 0.8^2 = 36 % of the action's
    variance (the collapsed fit: 1.0).
    """
    if report.excess_off_support_share > OFF_SUPPORT_SHARE_THRESHOLD:
        floor = report.support["data"]["off_support"]
        return (
            f"PLAS: the CVAE decodes its latent box outside the data: {100 * report.off_support_share:.0f} % of box "
            f"decodes lie > {OFF_SUPPORT} action stds from any action of nearby data states, against "
            f"{100 * floor:.0f} % of the data's own actions (threshold: {100 * OFF_SUPPORT_SHARE_THRESHOLD:.0f} points "
            "more); see `sb3-latent analyze cvae`"
        )
    if report.mean_recon_ratio > RECON_RATIO_THRESHOLD:
        return (
            f"PLAS: the CVAE barely reconstructs the data's actions: RMSE {report.mean_recon_ratio:.2f} action stds "
            f"(mean over dimensions; threshold {RECON_RATIO_THRESHOLD}); see `sb3-latent analyze cvae`"
        )
    return None


def cvae_table(report: CVAEReport) -> str:
    """The report as printed tables (Markdown)."""
    lines = ["| action dim | std | recon RMSE | RMSE / std |", "|---:|---:|---:|---:|"]
    for i, (s, r, q) in enumerate(zip(report.action_std, report.recon_rmse, report.recon_ratio, strict=True)):
        lines.append(f"| {i} | {s:.3f} | {r:.3f} | {q:.2f} |")
    lines += ["", "| latent dim | KL (nats) | Var(mu) |", "|---:|---:|---:|"]
    for i, (kl, v) in enumerate(zip(report.kl_per_dim, report.mu_var_per_dim, strict=True)):
        lines.append(f"| {i} | {kl:.3f} | {v:.3f} |")
    lines += [
        "",
        f"| support distance (action stds) | median | p90 | mean | share > {OFF_SUPPORT} |",
        "|---|---:|---:|---:|---:|",
    ]
    names = {"data": "data's own actions", "uniform": "uniform box draws", "corners": "box corners",
             "reencoded": "uniform, re-encoded"}  # fmt: skip
    for key, label in names.items():
        s = report.support[key]
        lines.append(f"| {label} | {s['median']:.3f} | {s['p90']:.3f} | {s['mean']:.3f} | {s['off_support']:.3f} |")
    lines += [
        "",
        f"KL total {report.kl_total:.3f} nats; latent dims in use {report.active_dims_kl}/{report.latent_dim} "
        f"(KL > {ACTIVE_THRESHOLD}), {report.active_dims_var}/{report.latent_dim} (Var(mu) > {ACTIVE_THRESHOLD})",
        f"encoder means beyond the bound {report.max_latent_action:g}: {100 * report.beyond_bound_share:.2f} % of "
        f"components, {100 * report.beyond_bound_any_share:.2f} % of samples",
        f"re-encoding drift |D(s, mu(s, D(s, z))) - D(s, z)|: {report.reencode_drift:.3f} action stds; "
        f"mean reconstruction RMSE / std {report.mean_recon_ratio:.2f}",
    ]
    return "\n".join(lines)


def plot_cvae_report(report: CVAEReport, path: str | Path, title: str = "") -> Path:
    """One PNG of four panels: reconstruction, KL, support distances, |mu| against the bound."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    ax = axes[0, 0]
    x = np.arange(len(report.action_std))
    ax.bar(x - 0.2, report.action_std, 0.4, label="action std")
    ax.bar(x + 0.2, report.recon_rmse, 0.4, label="reconstruction RMSE")
    ax.set(xlabel="action dimension", ylabel="scaled action units", title="reconstruction")
    ax.legend()
    ax = axes[0, 1]
    x = np.arange(report.latent_dim)
    ax.bar(x - 0.2, report.kl_per_dim, 0.4, label="mean KL (nats)")
    ax.bar(x + 0.2, report.mu_var_per_dim, 0.4, label="Var(mu)")
    ax.axhline(ACTIVE_THRESHOLD, color="k", ls=":", label=f"in use above {ACTIVE_THRESHOLD}")
    ax.set(xlabel="latent dimension", title=f"KL {report.kl_total:.2f} nats", yscale="log")
    ax.legend()
    ax = axes[1, 0]
    floor = 1e-3
    bins = np.logspace(-3, math.log10(max(2.0, max(float(report.samples[k].max()) for k in report.support))), 40)
    for key in ("data", "uniform", "corners", "reencoded"):
        ax.hist(np.maximum(report.samples[key], floor), bins=bins, histtype="step", density=True, label=key)
    ax.axvline(OFF_SUPPORT, color="k", ls=":", label="off the support")
    ax.set(xscale="log", xlabel="support distance (action stds)", title="box decodes against the data")
    ax.legend()
    ax = axes[1, 1]
    ax.hist(report.samples["abs_mu_over_bound"], bins=50)
    ax.axvline(1.0, color="k", ls=":")
    ax.set(xlabel="|mu| / max_latent_action", title=f"{100 * report.beyond_bound_share:.2f} % beyond the bound")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_cvae_report(report: CVAEReport, out_dir: str | Path, title: str = "", **meta: Any) -> dict[str, str]:
    """``cvae_report.json`` and ``cvae_report.png`` in ``out_dir``; returns their paths."""
    from sb3_latent.atomic import atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    payload = {**meta, **report.to_dict(), "warning": cvae_warning(report)}
    atomic_write_text(out / CVAE_REPORT_JSON, json.dumps(payload, indent=2))
    png = plot_cvae_report(report, out / CVAE_REPORT_PNG, title)
    return {"json": str(out / CVAE_REPORT_JSON), "png": str(png)}


def data_report(
    cvae: ConditionalVAE, data: Any, max_latent_action: float = MAX_LATENT_ACTION, **kwargs: Any
) -> CVAEReport:
    """:func:`cvae_report` on an ``OfflineData`` (its observations and scaled actions)."""
    return cvae_report(cvae, data.observations, data.scaled_actions(), max_latent_action, **kwargs)


def run_dir_report(
    run_dir: str | Path, max_latent_action: float | None = None, **kwargs: Any
) -> tuple[CVAEReport, dict[str, Any]]:
    """The report of a PLAS run folder's CVAE on its dataset (at the run's latent bound unless
    ``max_latent_action`` is given); also returns what identifies it."""
    import sb3_latent.data as sd
    from sb3_latent.plas.agent import CVAE_FILE
    from sb3_latent.plas.latent_box import is_auto, read_latent_box
    from sb3_latent.zoo.config import ConfigError
    from sb3_latent.zoo.keys import PLAS_KEYS
    from sb3_latent.zoo.runs import parse_hyperparams, read_yaml

    run = Path(run_dir)
    if not (run / "args.yml").is_file() or not (run / CVAE_FILE).is_file():
        raise ConfigError(f"{run} is not a PLAS run folder (no args.yml / {CVAE_FILE}).")
    dataset = str(read_yaml(run / "args.yml")["dataset"])
    hp = parse_hyperparams(read_yaml(run / "config.yml")) if (run / "config.yml").is_file() else {}
    if max_latent_action is None:
        max_latent_action = hp.get("max_latent_action", PLAS_KEYS["max_latent_action"])
        if is_auto(max_latent_action):
            max_latent_action = read_latent_box(run)
    bound = float(max_latent_action)
    cvae = ConditionalVAE.load(run / CVAE_FILE)
    report = data_report(cvae, sd.load(dataset), bound, **kwargs)
    return report, {"dataset": dataset, "cvae": str(run / CVAE_FILE), "max_latent_action": bound}
