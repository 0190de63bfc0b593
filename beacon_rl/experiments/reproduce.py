"""`beacon reproduce`: the paper's experiment of one domain, end to end, into one folder.

Stages (each skipped or resumed when its output is already there, so an interrupted run continues):
1. demonstrations: every set of the domain's DEMO_SETS (tasks/), via collect.collect -> DIR/demos/SET,
   with the preset's action noise (DART: noisy execution, clean labels);
2. training: every row of the domain's table, once per training seed (seed, seed + 1, ...), via
   training.train_row -> DIR/rows/ROW/seedS/train (resumed from latest.pt when present); the
   checkpoint evaluated is the one with the best closed-loop success on validation episodes
   (training.RolloutSelection; seeded apart from the test episodes), or the last one;
3. evaluation: every row and seed on the same seeded test episodes (evaluate.evaluate_policy) at
   k = 1.0, with a few GIFs, and the row's demonstrator on those same episodes; stalk: the BEACON
   policies also at k = 0.1 and 0.5 (their k = 1.0 runs are the row's own), and the billiard search
   baseline on the same initial states for the entropy figure; door: the latch / handle belief over
   a PTHB episode;
4. DIR/results.md (the paper's table layout, our figures beside the paper's, rates with their 95%
   Wilson interval and trial count, the between-seed spread), DIR/results.json (per row: the metrics
   of the episodes pooled over the seeds, `seeds: [{seed, success_rate, episodes}]`,
   `demonstrator_success_rate`), DIR/*.png, one logger run per row and seed under DIR/logs (wandb:
   grouped by the reproduction, offline unless wandb is configured).

Presets (`PRESETS`): "full" is the paper's protocol (50 demos per set, >= 100 eval episodes per
row); "quick" is the short check (its run time: docs/benchmarks.md); "tiny" is the test's smoke run.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from beacon_rl.data.dataset_store import MANIFEST
from beacon_rl.experiments.collect import collect
from beacon_rl.experiments.evaluate import (
    ENTROPY,
    METRICS,
    Evaluation,
    entropy_trace,
    evaluate_policy,
    format_table,
    run_first_episodes,
    save_videos,
)
from beacon_rl.experiments.rollouts import episode_outcomes
from beacon_rl.experiments.stats import rate_with_interval
from beacon_rl.experiments.training import RolloutSelection, train_row
from beacon_rl.experts import make_demonstrator, make_scripted_policy
from beacon_rl.files import write_json
from beacon_rl.tasks import DEMO_SETS, DOMAIN_ROWS, ROWS, env_config, make_recording_env, parse_k, record_next_keys
from beacon_rl.trainers.loggers import finish, log_run, make_logger
from beacon_rl.transforms.noise_keys import NoiseKeys

ABLATION_K = ("0.1", "0.5", "1.0")
STALK_BELIEF_DEMONSTRATORS = ("belief", "belief_markov")  # the phase machine, the Markovian one


@dataclass(frozen=True)
class Preset:
    """Sizes of one reproduction. training: overrides of the policy and trainer configs (see
    experiments.training.build_configs); encoder: overrides of the particle-set encoder's settings
    (rows whose condition is "particle_set"); eval_max_steps caps evaluation episodes (None: the
    env's own cap, 400 stalk / 500 door steps); showcase: GIF episodes per row; stalk_demonstrator:
    which belief-reading stalk demonstrator records the belief sets (STALK_BELIEF_DEMONSTRATORS);
    seeds: training seeds per row; selection_episodes: validation episodes per candidate checkpoint
    (0: evaluate the last checkpoint), selection_candidates: how many; action_noise: the DART sigma of
    the demonstrations (collect.collect; None: the domain's default)."""

    demos: int
    episodes: int
    envs: int
    particles: int
    training: dict
    encoder: dict = dataclasses.field(default_factory=dict)
    showcase: int = 2
    eval_max_steps: int | None = None
    keep_failed: bool = False
    stalk_demonstrator: str = "belief"
    seeds: int = 1
    selection_episodes: int = 0
    selection_candidates: int = 3
    action_noise: float | None = None

    def training_overrides(self, row, seed: int) -> dict:
        """The row's training settings under this preset."""
        encoder = (
            {"condition_kwargs": {**row.condition_kwargs, **self.encoder}} if row.condition == "particle_set" else {}
        )
        return {**self.training, **encoder, "seed": seed}


PRESETS = {
    # 200 demos per set (the paper: 50, with which even the privileged row reached 26-34%: docs/results.md);
    # >= 100 eval episodes per row (ablation: 100 per k). Evaluation samples
    # with DDIM-10 (the paper: DDPM-100, 10x the network calls; `beacon eval --sampler ddpm` runs it)
    # 3 training seeds; the checkpoint with the best success on 20 validation episodes of 3 candidates; the
    # domains' default demonstration noise (tasks: ACTION_NOISE)
    "full": Preset(
        demos=200,
        episodes=100,
        envs=50,
        particles=1000,
        training={"steps": 3000, "sampler": "ddim"},
        seeds=3,
        selection_episodes=20,
    ),
    # the short check: 20 demos, 1500 steps, 20 episodes, 200 particles, DDIM-10, small U-Net; 1 seed,
    # the last checkpoint (no validation rollouts)
    "quick": Preset(
        demos=20,
        episodes=20,
        envs=20,
        particles=200,
        training={"steps": 1500, "batch_size": 64, "down_dims": (16, 32), "sampler": "ddim"},
        encoder={"latent_dim": 32, "embed_dim": 32, "num_particles": 64},
        showcase=1,
    ),
    # the end-to-end test: everything tiny, episodes capped at 30 steps
    "tiny": Preset(
        demos=2,
        episodes=2,
        envs=2,
        particles=16,
        training={"steps": 2, "batch_size": 8, "down_dims": (8, 16), "sampler": "ddim", "num_inference_steps": 2},
        encoder={"latent_dim": 8, "embed_dim": 8, "num_heads": 2, "num_particles": 8},
        showcase=1,
        eval_max_steps=30,
        keep_failed=True,
        selection_episodes=2,
        selection_candidates=2,
    ),
}


def collect_demos(domain: str, out: Path, preset: Preset, seed: int, progress: bool) -> dict[str, Path]:
    """Every demonstration set of the domain (kept if already written), by name -> folder."""
    folders = {}
    for i, (name, demo_set) in enumerate(DEMO_SETS.items()):
        set_domain, demonstrator, k = demo_set.domain, demo_set.demonstrator, demo_set.k
        if set_domain != domain:
            continue
        folder = out / "demos" / name
        if (set_domain, demonstrator) == ("stalk", "belief"):
            demonstrator = preset.stalk_demonstrator
        if not (folder / MANIFEST).exists():
            collect(
                domain,
                demonstrator,
                preset.demos,
                seed + 1000 * i,
                folder,
                k=k,
                envs=min(preset.demos, 50),
                keep_failed=preset.keep_failed,
                particles=preset.particles,
                progress=progress,
                action_noise=preset.action_noise,
            )
        folders[name] = folder
    return folders


def _config(domain: str, preset: Preset, k: str | None = None):
    config = env_config(domain, parse_k(k, domain))
    return config if preset.eval_max_steps is None else dataclasses.replace(config, max_steps=preset.eval_max_steps)


def _recording_env_factory(domain: str, config, particles: int):
    """make_env(env_seeds, filter_seeds, noise_seeds) of the recording stack (run_first_episodes): the
    initial states of the eval stack, and the episode keys of a scripted policy's draws (NoiseKeys)."""

    def make_env(env_seeds, filter_seeds, noise_seeds):
        env = make_recording_env(
            domain, len(env_seeds), config, env_seeds, filter_seed=filter_seeds, particles=particles
        )
        return env.append_transform(NoiseKeys(noise_seeds))

    return make_env


def billiard_traces(preset: Preset, seed: int, progress: bool) -> list[torch.Tensor]:
    """Entropy traces of the billiard search on the stalk's evaluation episodes (k = 1.0, same seeds)."""
    config = _config("stalk", preset, "1.0")
    run = run_first_episodes(
        _recording_env_factory("stalk", config, preset.particles),
        lambda s: make_scripted_policy("stalk", "billiard", config, s),
        preset.episodes,
        preset.envs,
        seed,
        keys=[ENTROPY],
        next_keys=("done", ENTROPY),
        desc="billiard",
        progress=progress,
    )
    return [entropy_trace(ep) for ep in run]


def row_demonstrator(row, preset: Preset) -> str:
    """The demonstrator that recorded the row's demonstrations under this preset."""
    demonstrator = DEMO_SETS[row.demos].demonstrator
    return preset.stalk_demonstrator if (row.domain, demonstrator) == ("stalk", "belief") else demonstrator


def demonstrator_success(row, preset: Preset, config, seed: int, progress: bool) -> dict:
    """Success of the row's demonstrator, as it recorded the row's demonstrations (its config: the demo
    set's), on the row's test episodes (the base env `config`, evaluate_policy's env and filter seeds)."""
    domain, demonstrator = row.domain, row_demonstrator(row, preset)
    recorded_as = env_config(domain, parse_k(DEMO_SETS[row.demos].k, domain))
    run = run_first_episodes(
        _recording_env_factory(domain, config, preset.particles),
        lambda s: make_demonstrator(domain, demonstrator, recorded_as, s),
        preset.episodes,
        preset.envs,
        seed,
        keys=[],
        next_keys=record_next_keys(domain),
        desc=f"demonstrator {demonstrator}",
        progress=progress,
    )
    rate, ci = rate_with_interval(episode_outcomes(run).get(("metrics", "success")))
    return {"demonstrator_success_rate": rate, "demonstrator_success_ci95": ci, "demonstrator_episodes": len(run)}


def pooled_metrics(domain: str, runs: list[tuple[int, Evaluation]]) -> dict:
    """The metrics of the episodes of every seed together, and each seed's success rate."""
    pooled = METRICS[domain]([ep for _, ev in runs for ep in ev.episodes])
    pooled["seeds"] = [
        {"seed": s, "success_rate": ev.metrics["success_rate"], "episodes": ev.metrics["episodes"]} for s, ev in runs
    ]
    return pooled


def _cell(ours: float, paper, fmt: str = "{:.1f}") -> str:
    return f"{fmt.format(ours)} ({'-' if paper is None else paper})"


def _rate(m: dict, rate: str, ci: str, paper) -> str:
    lo, hi = m[ci]
    return f"{100 * m[rate]:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] n={m['episodes']} ({paper})"


def _seeds(m: dict) -> str:
    """The between-seed spread: each seed's success rate (%), and the row's demonstrator on the same episodes."""
    spread = " / ".join(f"{100 * e['success_rate']:.0f}" for e in m["seeds"])
    demo = m.get("demonstrator_success_rate")
    return f"{spread} | {'-' if demo is None else f'{100 * demo:.0f}'}"


def results_markdown(domain: str, results: dict, preset_name: str) -> str:
    """results.md: the paper's table with our figures, each cell 'ours (paper)'."""
    rows = results["rows"]
    lines = [
        f"# BEACON reproduction: {domain} ({preset_name} preset)",
        "",
        "Each cell: our figure (the paper's). Rates in %, with their 95% Wilson interval and trial count n, pooled",
        "over the training seeds; 'SR by seed' gives each seed's rate, 'Demo SR' the row's demonstrator on the same",
        "test episodes.",
        "",
    ]
    if domain == "stalk":
        lines += [
            "| Train -> Infer | SR % | SR by seed | Demo SR | Ins % | Steps | Dist (cm) | Align (deg) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for name, m in rows.items():
            p = ROWS[name].paper
            lines.append(
                f"| {ROWS[name].label} (`{name}`) | {_rate(m, 'success_rate', 'success_ci95', p['SR'])} | "
                f"{_seeds(m)} | {_rate(m, 'insertion_rate', 'insertion_ci95', p['Ins'])} | {_cell(m['steps_mean'], p['Steps'])} | "
                f"{_cell(m['dist_cm_mean'], p['Dist'], '{:.2f}')} | {_cell(m['align_deg_mean'], p['Align'])} |"
            )
        lines += [
            "",
            "## Ablation: the BEACON policy at initial belief spread k",
            "",
            "| k | episodes | steps (mean) | contacts (mean) | steps by seed | contacts by seed |",
            "|---|---|---|---|---|---|",
        ]
        for k, a in results["ablation"].items():
            by_seed = [
                " / ".join(f"{e[key]:.{d}f}" for e in a["seeds"])
                for key, d in (("steps_mean", 1), ("contacts_mean", 2))
            ]
            lines.append(
                f"| {k} | {a['episodes']} | {a['steps_mean']:.1f} | {a['contacts_mean']:.2f} | {by_seed[0]} | {by_seed[1]} |"
            )
        e = results["entropy"]
        lines += [
            "",
            "## Belief entropy at the episode end (k = 1.0), nats",
            "",
            f"BEACON: {e['beacon_final_mean']:.2f}; billiard random search: {e['billiard_final_mean']:.2f}",
            "",
            "Figures: ablation.png, entropy.png; videos/ holds GIFs with the particle belief drawn.",
        ]
    else:
        lines += [
            "| Model | Features | SR % | SR by seed | Demo SR | T_exec | dtheta_H / dtheta_L (deg) | N_grasp |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for name, m in rows.items():
            p = ROWS[name].paper
            lines.append(
                f"| {ROWS[name].label} | {name} | {_rate(m, 'success_rate', 'success_ci95', p['SR'])} | "
                f"{_seeds(m)} | {_cell(m['steps_mean'], p['T_exec'])} | {m['dtheta_H_mean']:.1f} / {m['dtheta_L_mean']:.1f} "
                f"({p['dtheta_H']} / {p['dtheta_L']}) | {_cell(m['n_grasp_mean'], p['N_grasp'], '{:.2f}')} |"
            )
        lines += ["", "Figure: door_belief.png (latch and handle beliefs over a PTHB episode); videos/ holds GIFs."]
    return "\n".join(lines) + "\n"


def reproduce(
    domain: str,
    out,
    preset: Preset,
    seed: int = 0,
    logger: str = "csv",
    preset_name: str = "custom",
    progress: bool = True,
) -> dict:
    """Run the domain's whole experiment into `out`; returns results.json's content."""
    from beacon_rl.experiments import plots
    from beacon_rl.trainers.checkpoint import load_policy

    if domain not in DOMAIN_ROWS:
        raise ValueError(f"unknown domain {domain!r}; choose one of {', '.join(DOMAIN_ROWS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    group = f"reproduce_{domain}_{out.resolve().name}"
    started = time.perf_counter()
    write_json(
        out / "preset.json", {"domain": domain, "seed": seed, "preset": preset_name, **dataclasses.asdict(preset)}
    )
    demos = collect_demos(domain, out, preset, seed, progress)
    config = _config(domain, preset, "1.0" if domain == "stalk" else None)
    results = {"domain": domain, "rows": {}}
    seeds = [seed + i for i in range(preset.seeds)]
    evaluations, checkpoints, demonstrators = {}, {}, {}
    for name in DOMAIN_ROWS[domain]:
        row, runs = ROWS[name], []
        for training_seed in seeds:
            seed_dir = out / "rows" / name / f"seed{training_seed}"
            run_logger = make_logger(logger, out / "logs", f"{name}_seed{training_seed}", group=group)
            if row.trained_as is None:
                selection = None
                if preset.selection_episodes:
                    selection = RolloutSelection(
                        preset.selection_episodes, training_seed, preset.selection_candidates, config, preset.envs
                    )
                checkpoints[name, training_seed] = train_row(
                    row,
                    demos[row.demos],
                    seed_dir / "train",
                    preset.training_overrides(row, training_seed),
                    run_logger,
                    progress,
                    selection,
                )
            else:  # the same training as another row (same data, keys and seed): evaluate that row's policy
                checkpoints[name, training_seed] = checkpoints[row.trained_as, training_seed]
            policy = load_policy(checkpoints[name, training_seed], row=row.trained_as or name)
            ev = evaluate_policy(
                row,
                policy,
                preset.episodes,
                seed,  # every row and training seed meets the same test episodes
                config,
                num_envs=preset.envs,
                particles=preset.particles,
                showcase=preset.showcase if training_seed == seeds[0] else 0,
                progress=progress,
            )
            seed_dir.mkdir(parents=True, exist_ok=True)
            write_json(seed_dir / "metrics.json", ev.metrics)
            videos = save_videos(row, ev.showcase, out / "videos", config)
            log_run(
                run_logger,
                {"row": name, "demos": row.demos, "seed": training_seed, **dataclasses.asdict(preset)},
                ev.metrics,
                {p.stem: p for p in videos},
            )
            finish(run_logger)
            runs.append((training_seed, ev))
            evaluations[name, training_seed] = (policy, ev)
        demonstrator = row_demonstrator(row, preset)
        if demonstrator not in demonstrators:
            demonstrators[demonstrator] = demonstrator_success(row, preset, config, seed, progress)
        results["rows"][name] = {**pooled_metrics(domain, runs), "demonstrator": demonstrator}
        results["rows"][name].update(demonstrators[demonstrator])
        write_json(out / "rows" / name / "metrics.json", results["rows"][name])
    figures = {}
    if domain == "stalk":
        per_k, results["ablation"], beacon_traces = {}, {}, []
        for k in ABLATION_K:
            runs = []
            for training_seed in seeds:
                policy, beacon = evaluations["beacon", training_seed]
                ev = (
                    beacon
                    if k == "1.0"
                    else evaluate_policy(
                        ROWS["beacon"],
                        policy,
                        preset.episodes,
                        seed,
                        _config("stalk", preset, k),
                        num_envs=preset.envs,
                        particles=preset.particles,
                        progress=progress,
                    )
                )
                runs.append((training_seed, ev))
            episodes = [ep for _, ev in runs for ep in ev.episodes]
            per_k[k] = {
                "steps": torch.tensor([ep.shape[0] for ep in episodes]),
                "contacts": torch.stack([ep.get(("next", "contacts"))[-1, 0] for ep in episodes]),
            }
            results["ablation"][k] = {
                "steps_mean": float(per_k[k]["steps"].double().mean()),
                "contacts_mean": float(per_k[k]["contacts"].double().mean()),
                "episodes": len(episodes),
                "seeds": [
                    {"seed": s, "steps_mean": ev.metrics["steps_mean"], "contacts_mean": ev.metrics["contacts_mean"]}
                    for s, ev in runs
                ],
            }
        for training_seed in seeds:
            beacon_traces += [entropy_trace(ep) for ep in evaluations["beacon", training_seed][1].episodes]
        billiard = billiard_traces(preset, seed, progress)
        results["entropy"] = {
            "beacon_final_mean": results["rows"]["beacon"]["entropy_final_mean"],
            "billiard_final_mean": float(torch.stack([t[-1] for t in billiard]).double().mean()),
        }
        figures["ablation"] = plots.ablation_bars(per_k, out / "ablation.png")
        figures["entropy"] = plots.entropy_curves(
            {"BEACON": beacon_traces, "billiard search": billiard}, out / "entropy.png"
        )
    else:
        from beacon_rl.transforms.categorical_belief import CategoricalBelief

        _, pthb = evaluations["PTHB", seeds[0]]
        if pthb.showcase:
            episode = pthb.showcase[0]
            centres = CategoricalBelief(episode.get("belief").shape[-1] // 2, config.epsilon).bin_centres
            figures["door_belief"] = plots.door_belief(
                episode.get("belief"), centres, episode.get(("truth", "thresholds"))[0], out / "door_belief.png"
            )
    write_json(out / "results.json", results)
    (out / "results.md").write_text(results_markdown(domain, results, preset_name))
    summary_logger = make_logger(logger, out / "logs", "figures", group=group)
    log_run(summary_logger, {"domain": domain, "preset": preset_name, "seed": seed}, {}, figures)
    print(format_table(results["rows"]))
    print(
        f"reproduction of {domain} ({preset_name}) took {time.perf_counter() - started:.0f} s -> {out / 'results.md'}"
    )
    return results
