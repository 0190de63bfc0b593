"""`beacon reproduce`: the paper's experiment of one domain, end to end, into one folder.

Stages (each skipped or resumed when its output is already there, so an interrupted run continues):
1. demonstrations: every set of the domain's DEMO_SETS (tasks/) that the preset's rows train on, via
   collect.collect -> DIR/demos/SET, with the preset's action noise (DART: noisy execution, clean labels)
   and the set's recording settings (DemoSet.settings: the stalk filter's);
2. training: every row of the domain's table, once per training seed (seed, seed + 1, ...), via
   training.train_row -> DIR/rows/ROW/seedS/train (resumed from latest.pt when present); the
   checkpoint evaluated is the one with the best closed-loop success on validation episodes
   (training.RolloutSelection; seeded apart from the test episodes), or the last one; with the preset's
   dagger rounds, each seed of the task's dagger_rows then runs DAgger from that checkpoint
   (dagger.run_dagger -> DIR/rows/ROW/seedS/dagger), its policy evaluated like the row's and entered
   beside it (results.json: the row's "dagger");
3. evaluation: every row and seed on the same seeded test episodes (evaluate.evaluate_policy) under each
   of the task's test protocols (Task.test_protocols; the stalk: k in [0, 1], and k = 1), with a few GIFs,
   and the row's demonstrator on those same episodes; stalk: the BEACON
   policies also at k = 0.1 and 0.5 (their k = 1.0 runs are the row's own), and the billiard search
   baseline on the same initial states for the entropy figure; door: the latch / handle belief over
   a PTHB episode;
4. DIR/results.md (the paper's table layout, our figures beside the paper's, rates with their 95%
   Wilson interval and trial count, the between-seed spread), DIR/results.json (per row: the metrics
   of the episodes pooled over the seeds, `seeds: [{seed, success_rate, episodes}]`,
   `demonstrator_success_rate`), DIR/*.png, one logger run per row and seed under DIR/logs (wandb:
   grouped by the reproduction, offline unless wandb is configured).

The work is a list of `Stage`s (reproduction_stages: each demonstration set, each (row, seed) training
and evaluation, each demonstrator, ablation and billiard run, each row's pooled entry), each naming the
stages whose outputs it takes. A backend runs them: run_in_order, in turn in this process (the
default), or ray_backend.RayBackend, as Ray tasks (`--backend ray`); both call these stage functions,
so the files are the same. Every file a stage writes appears whole (datasets, checkpoints and JSON
through a rename, GIFs and figures through `publish`), so a stage killed midway leaves nothing that
looks finished, and its rerun resumes. The evaluations' outputs are kept in DIR/stages (stored_outputs,
keyed by their settings and the checkpoint's bytes), so a rerun evaluates only what changed.

Presets (`PRESETS`): "full" is the paper's protocol (50 demos per set, >= 100 eval episodes per
row); "quick" is the short check (its run time: docs/benchmarks.md); "tiny" is the test's smoke run.
Rows beyond the paper's table that only the full protocol runs (FULL_ONLY_ROWS) are left out of both.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from beacon_rl.data.dataset_store import MANIFEST
from beacon_rl.experiments.collect import collect
from beacon_rl.experiments.dagger import LOG as DAGGER_LOG
from beacon_rl.experiments.dagger import DaggerConfig, run_dagger
from beacon_rl.experiments.evaluate import (
    Evaluation,
    checkpoint_filter,
    evaluate_policy,
    format_table,
    run_first_episodes,
    save_videos,
)
from beacon_rl.experiments.stored_outputs import describe, file_digest, stored_output
from beacon_rl.experiments.training import SELECTION_LOG, RolloutSelection, train_row, validation_seed
from beacon_rl.files import write_json
from beacon_rl.tasks import (
    DEMO_SETS,
    ROWS,
    env_config,
    get_task,
    make_demonstrator,
    make_recording_env,
    make_scripted_policy,
    parse_k,
    record_next_keys,
    task_rows,
)
from beacon_rl.tasks.stats import entropy_trace, episode_outcomes, mean_value, paired_difference, rate_with_interval
from beacon_rl.tasks.tables import interval_cell, rows_table
from beacon_rl.tasks.task import ENTROPY
from beacon_rl.trainers.checkpoint import load_policy, read_checkpoint
from beacon_rl.trainers.loggers import finish, log_run, make_logger
from beacon_rl.transforms.noise_keys import NoiseKeys

ABLATION_K = ("0.1", "0.5", "1.0")
# the phase machine committing on its belief alone (the default), the same with a hidden step budget (the runs
# before it), the Markovian one
STALK_BELIEF_DEMONSTRATORS = ("belief_untimed", "belief", "belief_markov")
# rows only the full reproduction runs: BEACON trained and tested with the paper's eq. 1 filter (its own demos)
FULL_ONLY_ROWS = ("beacon_paper_likelihood",)


@dataclass(frozen=True)
class Preset:
    """Sizes of one reproduction. training: overrides of the policy and trainer configs (see
    experiments.training.build_configs); encoder: overrides of the particle-set encoder's settings
    (rows whose condition is "particle_set"); eval_max_steps caps evaluation episodes (None: the
    env's own cap, 400 stalk / 500 door steps); showcase: GIF episodes per row; stalk_demonstrator:
    which belief-reading stalk demonstrator records the belief sets (STALK_BELIEF_DEMONSTRATORS);
    seeds: training seeds per row; selection_episodes: validation episodes per candidate checkpoint
    (0: evaluate the last checkpoint), selection_candidates: how many; action_noise: the DART sigma of
    the demonstrations (collect.collect; None: the domain's default); skip_rows: rows of the domain this
    preset leaves out (with the demonstration sets only they train on); dagger: the DAgger rounds run from
    each training seed of the task's dagger_rows (None: none; its seed is the training seed's)."""

    demos: int
    episodes: int
    envs: int
    particles: int
    training: dict
    encoder: dict = dataclasses.field(default_factory=dict)
    showcase: int = 2
    eval_max_steps: int | None = None
    keep_failed: bool = False
    stalk_demonstrator: str = STALK_BELIEF_DEMONSTRATORS[0]
    seeds: int = 1
    selection_episodes: int = 0
    selection_candidates: int = 3
    action_noise: float | None = None
    skip_rows: tuple[str, ...] = ()
    dagger: DaggerConfig | None = None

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
    # domains' default demonstration noise (tasks: ACTION_NOISE); DAgger from the dagger rows' selected
    # checkpoints: 2 rounds of 50 episodes, 750 fine-tune steps each (door PTHO: +18 points, docs/results.md)
    "full": Preset(
        demos=200,
        episodes=100,
        envs=50,
        particles=1000,
        training={"steps": 3000, "sampler": "ddim"},
        seeds=3,
        selection_episodes=20,
        dagger=DaggerConfig(rounds=2, episodes_per_round=50, steps_per_round=750),
    ),
    # the short check: 100 demos, 1500 steps at batch 128 with the default U-Net, 20 episodes, 200 particles,
    # DDIM-10; 1 seed, the last checkpoint (no validation rollouts)
    "quick": Preset(
        demos=100,
        episodes=20,
        envs=20,
        particles=200,
        training={"steps": 1500, "batch_size": 128, "sampler": "ddim"},
        encoder={"latent_dim": 32, "embed_dim": 32, "num_particles": 64},
        showcase=1,
        skip_rows=FULL_ONLY_ROWS,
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
        skip_rows=FULL_ONLY_ROWS,
        dagger=DaggerConfig(rounds=1, episodes_per_round=2, steps_per_round=2, envs=2, max_steps=30),
    ),
}


def collect_demo_set(domain: str, out: Path, preset: Preset, seed: int, name: str, progress: bool, device=None) -> Path:
    """One demonstration set of the domain into DIR/demos/NAME (kept if already written: the dataset
    store writes a set whole, so a folder with a manifest is complete)."""
    demo_set = DEMO_SETS[name]
    folder = out / "demos" / name
    if not (folder / MANIFEST).exists():
        collect(
            domain,
            set_demonstrator(name, preset),
            preset.demos,
            demo_set_seed(name, seed),
            folder,
            k=demo_set.k,
            envs=min(preset.demos, 50),
            keep_failed=preset.keep_failed,
            progress=progress,
            action_noise=preset.action_noise,
            device=device,
            **set_settings(name, preset),
        )
    return folder


def demo_set_seed(name: str, seed: int) -> int:
    """The seed of demonstration set `name`: seed + 1000 x the place of what it records (domain, demonstrator,
    k) among DEMO_SETS' (registration order). A set that differs from an earlier one only in its recording
    settings records the same scenes, and adding one moves no other set's episodes."""
    recorded = list(dict.fromkeys((s.domain, s.demonstrator, s.k) for s in DEMO_SETS.values()))
    demo_set = DEMO_SETS[name]
    return seed + 1000 * recorded.index((demo_set.domain, demo_set.demonstrator, demo_set.k))


def set_settings(name: str, preset: Preset) -> dict:
    """The recording settings of demonstration set `name` under this preset: the preset's particles, then the
    set's own (DemoSet.settings, e.g. the stalk filter's belief_filter)."""
    return {"particles": preset.particles, **DEMO_SETS[name].settings}


def preset_rows(domain: str, preset: Preset) -> tuple[str, ...]:
    """The domain's rows this preset reproduces, in registration order."""
    return tuple(name for name in task_rows(domain) if name not in preset.skip_rows)


def domain_demo_sets(domain: str, preset: Preset) -> list[str]:
    """The demonstration sets the preset's rows of the domain train on, in DEMO_SETS order."""
    used = {ROWS[name].demos for name in preset_rows(domain, preset)}
    return [name for name in DEMO_SETS if name in used]


def collect_demos(domain: str, out: Path, preset: Preset, seed: int, progress: bool) -> dict[str, Path]:
    """Every demonstration set the preset's rows of the domain train on (kept if already written), by name."""
    return {
        name: collect_demo_set(domain, out, preset, seed, name, progress) for name in domain_demo_sets(domain, preset)
    }


def _config(domain: str, preset: Preset, k: str | None = None):
    config = env_config(domain, parse_k(k, domain))
    return config if preset.eval_max_steps is None else dataclasses.replace(config, max_steps=preset.eval_max_steps)


def _recording_env_factory(domain: str, config, particles: int, device=None, **settings):
    """make_env(env_seeds, filter_seeds, noise_seeds) of the recording stack (run_first_episodes): the
    initial states of the eval stack on `device`, and the episode keys of a scripted policy's draws
    (NoiseKeys); `settings`: the other recording settings (make_recording_env's)."""

    def make_env(env_seeds, filter_seeds, noise_seeds):
        env = make_recording_env(
            domain,
            len(env_seeds),
            config,
            env_seeds,
            filter_seed=filter_seeds,
            particles=particles,
            device=device,
            **settings,
        )
        return env.append_transform(NoiseKeys(noise_seeds))

    return make_env


def billiard_traces(preset: Preset, seed: int, progress: bool, device=None) -> list[torch.Tensor]:
    """Entropy traces of the billiard search on the stalk's evaluation episodes (k = 1.0, same seeds)."""
    config = _config("stalk", preset, "1.0")
    run = run_first_episodes(
        _recording_env_factory("stalk", config, preset.particles, device),
        lambda s: make_scripted_policy("stalk", "billiard", config, s).to(device),
        preset.episodes,
        preset.envs,
        seed,
        keys=[ENTROPY],
        next_keys=("done", ENTROPY),
        desc="billiard",
        progress=progress,
    )
    return [entropy_trace(ep) for ep in run]


def set_demonstrator(name: str, preset: Preset) -> str:
    """The demonstrator that records demonstration set `name` under this preset (its stalk_demonstrator
    stands in for the stalk's belief reader)."""
    demo_set = DEMO_SETS[name]
    stalk_belief = (demo_set.domain, demo_set.demonstrator) == ("stalk", "belief")
    return preset.stalk_demonstrator if stalk_belief else demo_set.demonstrator


def row_demonstrator(row, preset: Preset) -> str:
    """The demonstrator that recorded the row's demonstrations under this preset."""
    return set_demonstrator(row.demos, preset)


def demonstrator_success(row, preset: Preset, config, seed: int, progress: bool, device=None) -> dict:
    """Success of the row's demonstrator, as it recorded the row's demonstrations (its config and recording
    settings: the demo set's), on the row's test episodes (the base env `config`, evaluate_policy's env and
    filter seeds)."""
    domain, demonstrator = row.domain, row_demonstrator(row, preset)
    recorded_as = env_config(domain, parse_k(DEMO_SETS[row.demos].k, domain))
    run = run_first_episodes(
        _recording_env_factory(domain, config, device=device, **set_settings(row.demos, preset)),
        lambda s: make_demonstrator(domain, demonstrator, recorded_as, s).to(device),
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
    pooled = get_task(domain).metrics([ep for _, ev in runs for ep in ev.episodes])
    pooled["seeds"] = [
        {"seed": s, "success_rate": ev.metrics["success_rate"], "episodes": ev.metrics["episodes"]} for s, ev in runs
    ]
    return pooled


def results_markdown(domain: str, results: dict, preset_name: str) -> str:
    """results.md: the task's table of rows with our figures, each cell 'ours (paper)' (Task.results_table),
    the domain's extra results (PAPER_EXTRAS), then the paired comparisons."""
    lines = [
        f"# BEACON reproduction: {domain} ({preset_name} preset)",
        "",
        "Each cell: our figure (the paper's). Rates in %, with their 95% Wilson interval and trial count n, pooled",
        "over the training seeds; 'SR by seed' gives each seed's rate, 'Demo SR' the row's demonstrator on the same",
        "test episodes.",
        "",
    ]
    lines += (get_task(domain).results_table or rows_table)(results)
    extras = PAPER_EXTRAS.get(domain)
    lines += extras.markdown(results) if extras else []
    lines += [
        "",
        "## Paired comparisons (the same episodes, seeds pooled)",
        "",
        "| rows | protocol | difference (points) | 95% interval | only the first / only the second | McNemar p |",
        "|---|---|---|---|---|---|",
    ]
    for pair, by_protocol in results["paired"].items():
        for protocol, d in by_protocol.items():
            lo, hi = d["difference_ci95"]
            lines.append(
                f"| {pair.replace('_vs_', ' vs ')} | {protocol} | {100 * d['difference']:+.1f} | "
                f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | {d['only_first']} / {d['only_second']} | {d['mcnemar_p']:.3g} |"
            )
    return "\n".join(lines + dagger_markdown(domain, results)) + "\n"


def dagger_markdown(domain: str, results: dict) -> list[str]:
    """results.md's DAgger table: each DAgger row against its behaviour cloning and its demonstrator, on the
    same episodes, and what DAgger cost."""
    entries = [
        (name, protocol, m) for protocol in results if protocol.startswith("rows")
        for name, m in results[protocol].items() if "dagger" in m
    ]  # fmt: skip
    if not entries:
        return []
    first = entries[0][2]["dagger"]
    lines = [
        "",
        f"## DAgger ({first['rounds']} rounds of {first['episodes_per_round']} labelled episodes, "
        f"{first['steps_per_round']} fine-tune steps each, from each seed's selected checkpoint)",
        "",
        "| row | protocol | BC SR % | DAgger SR % | DAgger by seed | Demo SR | DAgger / Demo | DAgger - BC (points) "
        "| McNemar p | labels by seed | extra minutes by seed |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, protocol, m in entries:
        d, paired = m["dagger"], m["dagger"]["vs_bc"]
        lo, hi = paired["difference_ci95"]
        by_seed = [" / ".join(f"{e[key]:{f}}" for e in d["seeds"]) for key, f in (("labels", "d"), ("minutes", ".1f"))]
        ratio = "-" if d["of_demonstrator"] is None else f"{d['of_demonstrator']:.2f}"
        lines.append(
            f"| {name} | {protocol} | {interval_cell(m)} | {interval_cell(d)} | "
            f"{' / '.join(format(100 * e['success_rate'], '.0f') for e in d['seeds'])} | "
            f"{100 * m['demonstrator_success_rate']:.0f} | {ratio} | "
            f"{100 * paired['difference']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}] | {paired['mcnemar_p']:.3g} | "
            f"{by_seed[0]} | {by_seed[1]} |"
        )
    return lines


def stalk_markdown(results: dict) -> list[str]:
    """The stalk's sections after Table 1: the k ablation and the belief entropy against the billiard search."""
    lines = [
        "",
        "## Ablation: the BEACON policy at initial belief spread k",
        "",
        "| k | episodes | steps (mean) | contacts (mean) | steps by seed | contacts by seed |",
        "|---|---|---|---|---|---|",
    ]
    for k, a in results["ablation"].items():
        by_seed = [
            " / ".join(f"{e[key]:.{d}f}" for e in a["seeds"]) for key, d in (("steps_mean", 1), ("contacts_mean", 2))
        ]
        lines.append(
            f"| {k} | {a['episodes']} | {a['steps_mean']:.1f} | {a['contacts_mean']:.2f} | {by_seed[0]} | {by_seed[1]} |"
        )
    e = results["entropy"]
    return lines + [
        "",
        "## Belief entropy at the episode end (k = 1.0), nats",
        "",
        f"BEACON: {e['beacon_final_mean']:.2f}; billiard random search: {e['billiard_final_mean']:.2f}",
        "",
        "Figures: ablation.png, entropy.png; videos/ holds GIFs with the particle belief drawn.",
    ]


def door_markdown(results: dict) -> list[str]:
    return ["", "Figure: door_belief.png (latch and handle beliefs over a PTHB episode); videos/ holds GIFs."]


def run_name(name: str, training_seed: int) -> str:
    """The logger run (and folder under DIR/logs) of a row's training seed."""
    return f"{name}_seed{training_seed}"


_OPEN_RUNS: dict[tuple[Path, str], object] = {}  # (log_dir, run name) -> the logger this process opened


@dataclass(frozen=True)
class RunLoggers:
    """The logger runs of one reproduction, under DIR/logs and in its group. A run is opened once per
    process, so a (row, seed)'s training and evaluation log to one run when they run in one process;
    `close_runs` ends what a process still holds (a Ray worker, which goes on to other tasks)."""

    kind: str
    log_dir: Path
    group: str

    def get(self, name: str):
        key = (self.log_dir, name)
        if key not in _OPEN_RUNS:
            _OPEN_RUNS[key] = make_logger(self.kind, self.log_dir, name, group=self.group)
        return _OPEN_RUNS[key]

    def finish(self, name: str) -> None:
        finish(_OPEN_RUNS.pop((self.log_dir, name), None))


def close_runs() -> None:
    """Finish every logger run this process opened and has not finished."""
    while _OPEN_RUNS:
        finish(_OPEN_RUNS.popitem()[1])


def publish(path: Path, write: Callable[[Path], object]) -> Path:
    """Write a file through a hidden name beside it, then rename it into place: a reader (or a rerun) never
    sees half a file."""
    partial = path.with_name(f".{path.stem}.partial{path.suffix}")
    write(partial)
    os.replace(partial, path)
    return path


def publish_videos(row, episodes: list, folder: Path, config, progress: bool = True) -> list[Path]:
    """save_videos through a partial folder of the row's own, each GIF renamed into `folder` when written.
    Without episodes it touches nothing: the row's other evaluations (its k = 1 and DAgger ones) run beside the
    one that writes its GIFs."""
    if not episodes:
        return []
    partial = folder / f".{row.name}.partial"
    shutil.rmtree(partial, ignore_errors=True)  # left by a killed attempt
    paths = []
    for written in save_videos(row, episodes, partial, config, progress):
        paths.append(folder / written.name)
        os.replace(written, paths[-1])
    shutil.rmtree(partial, ignore_errors=True)
    return paths


def training_seeds(preset: Preset, seed: int) -> list[int]:
    return [seed + i for i in range(preset.seeds)]


def train_stage(
    out: Path,
    name: str,
    training_seed: int,
    demos: Path,
    preset: Preset,
    config,
    loggers: RunLoggers,
    progress: bool,
    device=None,
) -> Path:
    """Train (or resume) row `name` with one training seed into DIR/rows/ROW/seedS/train; returns the
    checkpoint to evaluate (train_row: a finished training is only read back)."""
    row = ROWS[name]
    run_logger = loggers.get(run_name(name, training_seed))
    selection = None
    if preset.selection_episodes:
        selection = RolloutSelection(
            preset.selection_episodes, training_seed, preset.selection_candidates, config, preset.envs
        )
    seed_dir = out / "rows" / name / f"seed{training_seed}"
    overrides = preset.training_overrides(row, training_seed)
    return train_row(row, demos, seed_dir / "train", overrides, run_logger, progress, selection, device=device)


def evaluate_stage(
    out: Path,
    name: str,
    training_seed: int,
    checkpoint: Path,
    preset: Preset,
    config,
    seed: int,
    showcase: int,
    loggers: RunLoggers,
    progress: bool,
    device=None,
    tag: str = "",
) -> Evaluation:
    """Evaluate a (row, training seed)'s checkpoint on the test episodes of `seed` (every row and training
    seed meets the same) under the base env `config` of one test protocol (`tag`: "" the main one, "_k1"):
    DIR/rows/ROW/seedS/metrics{tag}.json, GIFs of `showcase` episodes, its logger run (the training's for the
    main protocol, NAME{tag}_seedS for another)."""
    row = ROWS[name]
    logged_as = run_name(f"{name}{tag}", training_seed)
    run_logger = loggers.get(logged_as)
    policy = load_policy(checkpoint, row=row.trained_as or name, device=device)
    ev = evaluate_policy(
        row,
        policy,
        preset.episodes,
        seed,
        config,
        num_envs=preset.envs,
        showcase=showcase,
        progress=progress,
        **checkpoint_filter(read_checkpoint(checkpoint)),
    )
    seed_dir = out / "rows" / name / f"seed{training_seed}"
    seed_dir.mkdir(parents=True, exist_ok=True)
    write_json(seed_dir / f"metrics{tag}.json", ev.metrics)
    videos = publish_videos(row, ev.showcase, out / "videos", config, progress)
    log_run(
        run_logger,
        {"row": name, "demos": row.demos, "seed": training_seed, "test_k": getattr(config, "k", None),
         **dataclasses.asdict(preset)},
        ev.metrics,
        {p.stem: p for p in videos},
    )  # fmt: skip
    loggers.finish(logged_as)
    return ev


def ablation_stage(checkpoint: Path, k: str, preset: Preset, seed: int, progress: bool, device=None) -> Evaluation:
    """The stalk BEACON policy of one training seed on the test episodes at initial belief spread k."""
    return evaluate_policy(
        ROWS["beacon"],
        load_policy(checkpoint, row="beacon", device=device),
        preset.episodes,
        seed,
        _config("stalk", preset, k),
        num_envs=preset.envs,
        progress=progress,
        **checkpoint_filter(read_checkpoint(checkpoint)),
    )


def rows_key(tag: str) -> str:
    """results.json's entry of a test protocol's rows: "rows" (the main one), "rows_at_k1", ..."""
    return f"rows_at_{tag[1:]}" if tag else "rows"


def row_stage(
    out: Path, name: str, preset: Preset, seeds: list[int], evaluations: list, demonstrator: dict, tag: str = ""
) -> dict:
    """The row's entry of results.json, also written to DIR/rows/ROW/metrics{tag}.json: its seeds' episodes
    pooled, its demonstrator's success on the same test episodes."""
    row = ROWS[name]
    result = {
        **pooled_metrics(row.domain, list(zip(seeds, evaluations))),
        "demonstrator": row_demonstrator(row, preset),
    }
    result.update(demonstrator)
    write_json(out / "rows" / name / f"metrics{tag}.json", result)
    return result


def dagger_rows(domain: str, preset: Preset) -> tuple[str, ...]:
    """The rows of the domain this preset runs DAgger on (none without preset.dagger)."""
    rows = preset_rows(domain, preset)
    return tuple(n for n in get_task(domain).dagger_rows if n in rows) if preset.dagger is not None else ()


def dagger_stage(
    out: Path, name: str, training_seed: int, checkpoint: Path, demos: Path, preset: Preset, config, progress: bool,
    device=None,
) -> Path:  # fmt: skip
    """preset.dagger's rounds from a (row, training seed)'s selected checkpoint, labelled by the row's
    demonstrator, into DIR/rows/ROW/seedS/dagger (run_dagger: resumable per round); its last checkpoint on
    the validation episodes the training's selection used (dagger/validation.json), which a shipped policy
    is chosen by. Returns the last checkpoint."""
    row = ROWS[name]
    folder = out / "rows" / name / f"seed{training_seed}" / "dagger"
    settings = dataclasses.replace(preset.dagger, seed=training_seed)
    demonstrator = row_demonstrator(row, preset)
    final = Path(run_dagger(row, demos, folder, settings, checkpoint, demonstrator=demonstrator, progress=progress,
                            device=device)["final"])  # fmt: skip
    if preset.selection_episodes and not (folder / "validation.json").exists():
        ev = evaluate_policy(
            row, load_policy(final, row=name, device=device), preset.selection_episodes,
            validation_seed(training_seed), config, num_envs=min(preset.envs, preset.selection_episodes),
            progress=progress, **checkpoint_filter(read_checkpoint(final)),
        )  # fmt: skip
        write_json(
            folder / "validation.json", {"success_rate": ev.metrics["success_rate"], "episodes": len(ev.episodes)}
        )
    return final


def dagger_entry(
    out: Path, name: str, preset: Preset, seeds: list[int], evaluations: list, bc: dict, tag: str = ""
) -> dict:
    """The `dagger` entry of a row of results.json (also DIR/rows/ROW/dagger{tag}.json): the DAgger policies of
    its seeds on the row's test episodes, pooled (the task's metrics, as in the row's own entry), against the
    row's own (`bc`) on the same episodes, with what DAgger cost per seed (labels, minutes of rollouts and
    fine-tunes) and each seed's validation success beside its behaviour-cloned checkpoint's (the selection's
    best candidate)."""
    pooled = pooled_metrics(ROWS[name].domain, list(zip(seeds, evaluations)))
    per_seed = []
    for s, entry in zip(seeds, pooled["seeds"]):
        seed_dir = out / "rows" / name / f"seed{s}"
        log = _read_json(seed_dir / "dagger" / DAGGER_LOG)
        validation = _read_json(seed_dir / "dagger" / "validation.json")
        selection = _read_json(seed_dir / "train" / SELECTION_LOG)
        per_seed.append({
            **entry,
            "labels": sum(r["labels"] for r in log["rounds"]),
            "minutes": sum(r["rollout_minutes"] + r["train_minutes"] for r in log["rounds"]),
            "validation_success_rate": validation.get("success_rate"),
            "bc_validation_success_rate": max((c["success_rate"] for c in selection.get("candidates", [])), default=None),
        })  # fmt: skip
    result = {
        **{k: v for k, v in pooled.items() if k != "seeds"},  # the task's metrics, as the row's own entry has them
        "seeds": per_seed,
        "rounds": preset.dagger.rounds,
        "episodes_per_round": preset.dagger.episodes_per_round,
        "steps_per_round": preset.dagger.steps_per_round,
        "labels": sum(e["labels"] for e in per_seed),
        "minutes": sum(e["minutes"] for e in per_seed),
        "of_demonstrator": pooled["success_rate"] / demo if (demo := bc["demonstrator_success_rate"]) else None,
        "vs_bc": paired_difference(pooled["success_per_episode"], bc["success_per_episode"]),
    }
    write_json(out / "rows" / name / f"dagger{tag}.json", result)
    return result


def _read_json(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


@dataclass(frozen=True)
class Stage:
    """One unit of a reproduction: `fn(**kwargs, **inputs)`, where `inputs` maps an argument to the name of
    the stage whose output it takes (a tuple of names: the list of their outputs). kind: its column in
    progress lines; log: where a backend that runs it in another process keeps what it prints."""

    name: str
    kind: str
    fn: Callable
    kwargs: dict
    log: Path
    inputs: dict = dataclasses.field(default_factory=dict)
    stored: Path | None = None  # where its output is kept for a rerun (stored_outputs; None: it resumes itself)

    def needs(self) -> list[str]:
        """The stages whose outputs this one takes, in the order `run` takes them."""
        return [n for names in self.inputs.values() for n in ((names,) if isinstance(names, str) else names)]

    def run(self, needed: list):
        """Run the stage on the outputs of `needs()`, in that order."""
        values, outputs = {}, iter(needed)
        for argument, names in self.inputs.items():
            values[argument] = next(outputs) if isinstance(names, str) else [next(outputs) for _ in names]
        if self.stored is None:
            return self.fn(**self.kwargs, **values)
        return stored_output(self.stored, self.key(needed), lambda: self.fn(**self.kwargs, **values))

    def key(self, needed: list) -> dict:
        """What its output depends on: its settings, and the bytes of each file it takes (checkpoints)."""
        settings = {k: describe(v) for k, v in self.kwargs.items() if k not in UNKEYED}
        return {"stage": self.name, "settings": settings, "inputs": [_digest(v) for v in needed]}


# stage arguments that do not change an output: where the reproduction is, its logger runs, progress bars
UNKEYED = ("out", "loggers", "progress")


def _digest(value):
    return file_digest(value) if isinstance(value, Path) else None


def reproduction_stages(
    domain: str, out: Path, preset: Preset, seed: int, loggers: RunLoggers, progress: bool, device=None
) -> list[Stage]:
    """The stages of the domain's experiment, each after those whose outputs it takes (the local backend's
    order): the demonstration sets; per row, each training seed's training and evaluation, the row's
    demonstrator (once per demonstrator) and the row's pooled entry; stalk: the ablation's evaluations and
    the billiard search. Every stage that runs envs, training or a policy runs them on `device`."""
    configs = {tag: _config(domain, preset, k) for tag, k in get_task(domain).test_protocols.items()}
    config = configs[""]
    seeds = training_seeds(preset, seed)
    logs = out / "logs"

    def stage(stage_name, kind, fn, inputs=None, /, **kwargs):  # evaluations keep their outputs for a rerun
        stored = out / "stages" / f"{stage_name}.pt" if kind == "eval" else None
        return Stage(stage_name, kind, fn, kwargs, logs / f"{stage_name}.log", inputs or {}, stored)

    stages = [
        stage(f"demos_{name}", "demos", collect_demo_set, domain=domain, out=out, preset=preset, seed=seed,
              name=name, progress=progress, device=device)
        for name in domain_demo_sets(domain, preset)
    ]  # fmt: skip
    common = dict(out=out, preset=preset, loggers=loggers, progress=progress, device=device)
    demonstrator_stages = {}
    for name in preset_rows(domain, preset):
        row = ROWS[name]
        for s in seeds:
            if row.trained_as is None:
                stages.append(
                    stage(f"train_{name}_seed{s}", "train", train_stage, {"demos": f"demos_{row.demos}"},
                          name=name, training_seed=s, config=config, **common)
                )  # fmt: skip
        demonstrator = row_demonstrator(row, preset)
        settings = DEMO_SETS[row.demos].settings  # a demonstrator stage per demonstrator and recording settings
        runs_as = "".join(f"_{value}" for value in settings.values())
        for tag, test_config in configs.items():  # each test protocol: the seeds' evaluations, the row's entry
            for s in seeds:
                showcase = preset.showcase if s == seeds[0] and not tag else 0
                stages.append(
                    stage(f"eval{tag}_{name}_seed{s}", "eval", evaluate_stage, {"checkpoint": f"train_{row.trained_as or name}_seed{s}"},
                          name=name, training_seed=s, seed=seed, showcase=showcase, config=test_config, tag=tag, **common)
                )  # fmt: skip
            if (demonstrator, runs_as, tag) not in demonstrator_stages:  # on the config of the first row it recorded
                demonstrator_stages[demonstrator, runs_as, tag] = f"demonstrator{tag}_{demonstrator}{runs_as}"
                stages.append(
                    stage(demonstrator_stages[demonstrator, runs_as, tag], "eval", demonstrator_success, row=row,
                          preset=preset, config=test_config, seed=seed, progress=progress, device=device)
                )  # fmt: skip
            inputs = {
                "evaluations": tuple(f"eval{tag}_{name}_seed{s}" for s in seeds),
                "demonstrator": demonstrator_stages[demonstrator, runs_as, tag],
            }
            stages.append(
                stage(f"row{tag}_{name}", "rows", row_stage, inputs, out=out, name=name, preset=preset, seeds=seeds, tag=tag)
            )  # fmt: skip
        if name in dagger_rows(domain, preset):
            stages += dagger_stages(stage, name, seeds, configs, seed, common)
    extras = PAPER_EXTRAS.get(domain)
    if extras is not None and extras.stages is not None:
        stages += extras.stages(stage, preset, seed, seeds, progress, device)
    return stages


def dagger_stages(stage: Callable, name: str, seeds: list[int], configs: dict, seed: int, common: dict) -> list[Stage]:
    """A DAgger row's stages: each training seed's rounds from its selected checkpoint, their policies'
    evaluations under each test protocol (on the row's test episodes), and the row's dagger entries."""
    row, out, preset = ROWS[name], common["out"], common["preset"]
    kept = {k: common[k] for k in ("out", "preset", "progress", "device")}
    stages = [
        stage(f"dagger_{name}_seed{s}", "train", dagger_stage,
              {"checkpoint": f"train_{name}_seed{s}", "demos": f"demos_{row.demos}"},
              name=name, training_seed=s, config=configs[""], **kept)
        for s in seeds
    ]  # fmt: skip
    for tag, test_config in configs.items():
        stages += [
            stage(f"eval_dagger{tag}_{name}_seed{s}", "eval", evaluate_stage, {"checkpoint": f"dagger_{name}_seed{s}"},
                  name=name, training_seed=s, seed=seed, showcase=0, config=test_config, tag=f"_dagger{tag}", **common)
            for s in seeds
        ]  # fmt: skip
        inputs = {"evaluations": tuple(f"eval_dagger{tag}_{name}_seed{s}" for s in seeds), "bc": f"row{tag}_{name}"}
        stages.append(stage(f"dagger{tag}_{name}", "rows", dagger_entry, inputs, out=out, name=name, preset=preset,
                            seeds=seeds, tag=tag))  # fmt: skip
    return stages


def stalk_stages(
    stage: Callable, preset: Preset, seed: int, seeds: list[int], progress: bool, device=None
) -> list[Stage]:
    """The stalk's stages besides the rows' (on `device`): the BEACON policies at k = 0.1 and 0.5 (k = 1.0: the
    BEACON row's own evaluations at k = 1) and the billiard search."""
    common = dict(preset=preset, seed=seed, progress=progress, device=device)
    stages = [
        stage(f"ablation_k{k}_seed{s}", "eval", ablation_stage, {"checkpoint": f"train_beacon_seed{s}"}, k=k, **common)
        for k in ABLATION_K[:-1]
        for s in seeds
    ]
    return stages + [stage("billiard", "eval", billiard_traces, **common)]


def run_in_order(stages: list[Stage]) -> dict:
    """The local backend: every stage in turn in this process; returns each stage's output by name."""
    outputs = {}
    for stage in stages:
        outputs[stage.name] = stage.run([outputs[name] for name in stage.needs()])
    return outputs


def stalk_results(results: dict, out: Path, preset: Preset, seeds: list[int], outputs: dict) -> dict:
    """results["ablation"] and results["entropy"] from the stalk's extra stages; their figures by name."""
    from beacon_rl.experiments import plots

    per_k, results["ablation"] = {}, {}
    beacon = [outputs[f"eval_k1_beacon_seed{s}"] for s in seeds]
    for k in ABLATION_K:
        runs = list(zip(seeds, beacon if k == "1.0" else [outputs[f"ablation_k{k}_seed{s}"] for s in seeds]))
        episodes = [ep for _, ev in runs for ep in ev.episodes]
        per_k[k] = {
            "steps": torch.tensor([ep.shape[0] for ep in episodes]),
            "contacts": torch.stack([ep.get(("next", "contacts"))[-1, 0] for ep in episodes]),
        }
        results["ablation"][k] = {
            "steps_mean": mean_value(per_k[k]["steps"]),
            "contacts_mean": mean_value(per_k[k]["contacts"]),
            "episodes": len(episodes),
            "seeds": [
                {"seed": s, "steps_mean": ev.metrics["steps_mean"], "contacts_mean": ev.metrics["contacts_mean"]}
                for s, ev in runs
            ],
        }
    beacon_traces = [entropy_trace(ep) for ev in beacon for ep in ev.episodes]
    billiard = outputs["billiard"]
    results["entropy"] = {
        "beacon_final_mean": results["rows_at_k1"]["beacon"]["entropy_final_mean"],
        "billiard_final_mean": mean_value(torch.stack([t[-1] for t in billiard])),
    }
    curves = {"BEACON": beacon_traces, "billiard search": billiard}
    return {
        "ablation": publish(out / "ablation.png", lambda path: plots.ablation_bars(per_k, path)),
        "entropy": publish(out / "entropy.png", lambda path: plots.entropy_curves(curves, path)),
    }


def door_results(results: dict, out: Path, preset: Preset, seeds: list[int], outputs: dict) -> dict:
    """The latch and handle beliefs over the first PTHB showcase episode (door_belief.png), when there is one."""
    from beacon_rl.experiments import plots
    from beacon_rl.transforms.categorical_belief import CategoricalBelief

    pthb = outputs[f"eval_PTHB_seed{seeds[0]}"]
    if not pthb.showcase:
        return {}
    episode = pthb.showcase[0]
    centres = CategoricalBelief(episode.get("belief").shape[-1] // 2, _config("door", preset).epsilon).bin_centres
    thresholds = episode.get(("truth", "thresholds"))[0]
    path = publish(
        out / "door_belief.png", lambda path: plots.door_belief(episode.get("belief"), centres, thresholds, path)
    )
    return {"door_belief": path}


@dataclass(frozen=True)
class PaperExtras:
    """What the paper reports for a domain besides its table of rows: stages(stage, preset, seed, seeds,
    progress, device) -> more stages; results(results, out, preset, seeds, outputs) adds to results.json and returns
    the figures by name; markdown(results) -> the lines results.md gives them."""

    stages: Callable | None = None
    results: Callable | None = None
    markdown: Callable = lambda results: []


# Table 1's k ablation and entropy figure, Table 2's belief figure; any other task reproduces its rows only
PAPER_EXTRAS = {
    "stalk": PaperExtras(stalk_stages, stalk_results, stalk_markdown),
    "door": PaperExtras(results=door_results, markdown=door_markdown),
}


def write_results(
    domain: str, out: Path, preset: Preset, preset_name: str, seed: int, loggers: RunLoggers, outputs: dict
) -> dict:
    """results.json, results.md and the figures from the stages' outputs; returns results.json's content."""
    seeds = training_seeds(preset, seed)
    results = {"domain": domain, "test_k": get_task(domain).test_protocols[""]}
    rows = preset_rows(domain, preset)
    for tag in get_task(domain).test_protocols:
        dagger = {name: {"dagger": outputs[f"dagger{tag}_{name}"]} for name in dagger_rows(domain, preset)}
        results[rows_key(tag)] = {name: {**outputs[f"row{tag}_{name}"], **dagger.get(name, {})} for name in rows}
    results["paired"] = {
        f"{a}_vs_{b}": {
            rows_key(tag): paired_difference(
                results[rows_key(tag)][a]["success_per_episode"], results[rows_key(tag)][b]["success_per_episode"]
            )
            for tag in get_task(domain).test_protocols
        }
        for a, b in get_task(domain).paired_rows
        if a in rows and b in rows
    }
    extras = PAPER_EXTRAS.get(domain)
    figures = extras.results(results, out, preset, seeds, outputs) if extras and extras.results else {}
    write_json(out / "results.json", results)
    publish(out / "results.md", lambda path: path.write_text(results_markdown(domain, results, preset_name)))
    log_run(loggers.get("figures"), {"domain": domain, "preset": preset_name, "seed": seed}, {}, figures)
    loggers.finish("figures")
    print(format_table(results["rows"]))
    return results


def reproduce(
    domain: str,
    out,
    preset: Preset,
    seed: int = 0,
    logger: str = "csv",
    preset_name: str = "custom",
    progress: bool = True,
    backend: Callable[[list[Stage]], dict] | None = None,
    device=None,
) -> dict:
    """Run the domain's whole experiment into `out`; returns results.json's content. `backend` runs the
    stages and returns their outputs by name: None runs them in turn here (run_in_order), ray_backend's
    RayBackend as tasks on a Ray cluster (in other processes, elsewhere: they get `out` as an absolute path).
    `device`: where envs, filters, training and policies run (None: cpu)."""
    get_task(domain)  # an unknown domain fails here
    out = Path(out) if backend is None else Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    loggers = RunLoggers(logger, out / "logs", f"reproduce_{domain}_{out.resolve().name}")
    started = time.perf_counter()
    write_json(
        out / "preset.json", {"domain": domain, "seed": seed, "preset": preset_name, **dataclasses.asdict(preset)}
    )
    stages = reproduction_stages(domain, out, preset, seed, loggers, progress, device)
    outputs = (backend or run_in_order)(stages)
    results = write_results(domain, out, preset, preset_name, seed, loggers, outputs)
    print(
        f"reproduction of {domain} ({preset_name}) took {time.perf_counter() - started:.0f} s -> {out / 'results.md'}"
    )
    return results
