"""`make demo`: the whole pipeline, end to end, on the embedded default.

1. plan an A* route in town01, drive it with the committed DDPG agent, draw it;
2. record the agent's drives in town01 (training town) and town02 (test town);
3. build the paper-protocol dataset (the paper's split) and a neutral-protocol one (1000
   frames);
4. train the paper's VQA model on the paper protocol and the strong model on the neutral
   protocol, each with its question-only and image-only baselines;
5. evaluate the committed explainer (`models/vqa-town01`, trained on other drives: other
   seeds, and never on town02) on the same fresh neutral test frames;
6. print Table III and the neutral-protocol tables, with the paths of the reports.

Every step writes into `out/` and is skipped when its result is already there, so an
interrupted demo continues where it stopped.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from whydrive.paths import AGENT_DIR, VQA_DIR
from whydrive.world.route import Route
from whydrive.world.town import Town

# Sized to finish in about ten minutes on two cores, at the paper's 30 frames/s: short
# routes (300-700 m) give enough turns for the paper's 5 segments per category.
DEMO_DRIVES = {"town01": {"routes": 14, "seed": 7}, "town02": {"routes": 10, "seed": 7}}
DEMO_FPS = 30
DEMO_SIZES = {"paper": "paper", "neutral": "1000"}
"""The paper protocol keeps the paper's split (250 train, 100 test frames, Table III); the
neutral one takes 1000 frames (800 train from town01, 100 test frames from each town), so
that its town02 figure rests on 100 frames rather than 50."""
DEMO_ROUTE_M = (300.0, 700.0)


def _drive_once(town: Town, route: Route, driver: str):
    from whydrive.env.town_env import TownDriveEnv

    if driver == "agent":
        from whydrive.agent.policy import load_agent_policy

        make_policy = load_agent_policy(AGENT_DIR)
    else:
        from whydrive.agent.expert import expert_policy as make_policy

    env = TownDriveEnv(town)
    policy, reset = make_policy(env.config)
    obs, info = env.reset(seed=0, options={"route": route, "speed": 4.0})
    reset()
    path = [(info["x"], info["y"])]
    while True:
        obs, _, terminated, truncated, info = env.step(policy(obs))
        path.append((info["x"], info["y"]))
        if terminated or truncated:
            break
    return info, np.array(path), env.episode_reward


def step_route(console: Console, out: Path, seed: int, driver: str) -> dict:
    import matplotlib.pyplot as plt

    from whydrive.sensors.birdseye import draw_town

    town = Town.named("town01")
    st = town.stats()
    console.print(f"[bold]town01[/]: {st['junctions']} T-junctions, {st['curves']} curves, "
                  f"{st['road_length_m'] / 1000:.2f} km of road, "
                  f"{sum(st['props'].values())} props")
    route = Route.random(town, np.random.default_rng(seed), min_m=600.0, max_m=1500.0)
    info, path, reward = _drive_once(town, route, driver)
    fig, ax = plt.subplots(figsize=(10, 8))
    draw_town(ax, town, route)
    ax.plot(path[:, 0], path[:, 1], color="black", lw=0.8, ls="--", zorder=7,
            label=f"driven by the {driver}")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"town01: A* route of {route.length:.0f} m, outcome {info['outcome']}")
    picture = out / "route.png"
    fig.savefig(picture, dpi=130, bbox_inches="tight")
    plt.close(fig)
    outcome = {"town": "town01", "driver": driver, "route_m": round(route.length, 1),
               "outcome": info["outcome"], "time_s": round(info["t_s"], 1),
               "mean_speed_mps": round(info["progress_m"] / max(info["t_s"], 1e-6), 2),
               "episode_reward": round(reward, 1), "birds_eye": str(picture)}
    (out / "outcome.json").write_text(json.dumps(outcome, indent=2))
    console.print(f"A* route of {route.length:.0f} m driven by the {driver}: "
                  f"[bold]{info['outcome']}[/] in {info['t_s']:.0f} s "
                  f"({outcome['mean_speed_mps']} m/s); bird's-eye view in {picture}")
    return outcome


def step_drives(console: Console, out: Path, driver: str) -> dict[str, Path]:
    from whydrive.drivelog.record import DriveConfig, record_drives

    paths = {}
    for town, spec in DEMO_DRIVES.items():
        cfg = DriveConfig(town=town, driver=driver,
                          model=str(AGENT_DIR) if driver == "agent" else None,
                          routes=spec["routes"], seed=spec["seed"], fps=DEMO_FPS,
                          route_min_m=DEMO_ROUTE_M[0], route_max_m=DEMO_ROUTE_M[1])
        res = record_drives(cfg, out / f"drive-{town}", workers=2)
        console.print(f"drives in {town}: {res['episodes']} episodes, {res['frames']} frames "
                      f"at 640x480, success {res['success_rate']:.0%} "
                      f"({res['wall_s']:.0f} s)")
        paths[town] = out / f"drive-{town}"
    return paths


def step_datasets(console: Console, out: Path, drives: dict[str, Path]) -> dict[str, Path]:
    from whydrive.dataset.build import BuildConfig, build_dataset

    paths = {}
    for protocol in ("paper", "neutral"):
        path = out / f"dataset-{protocol}"
        if not (path / "card.json").exists():
            build_dataset([drives["town01"], drives["town02"]], path,
                          BuildConfig(protocol=protocol, size=DEMO_SIZES[protocol]))
        card = json.loads((path / "card.json").read_text())
        console.print(f"dataset ({protocol} protocol): {card['frames']} frames, "
                      f"{card['questions']} questions, card in {path / 'card.md'}")
        paths[protocol] = path
    return paths


def step_vqa(console: Console, out: Path, datasets: dict[str, Path]) -> dict[str, dict]:
    from whydrive.vqa.recipes import config_for, train_config_for
    from whydrive.vqa.train import train_vqa

    results = {}
    for name, kind, protocol in (("paper", "paper", "paper"),
                                 ("strong", "strong", "neutral")):
        model_dir = out / f"vqa-{name}-{protocol}"
        if not (model_dir / "model.pt").exists():
            # One answer head, where the default has three, to keep the demo within ten
            # minutes; the committed explainer (evaluated below) has all three.
            train_vqa(datasets[protocol], model_dir, config_for(kind),
                      train_config_for(kind, datasets[protocol], members=1))
        results[f"{name}/{protocol}"] = _evaluated(model_dir, datasets[protocol],
                                                   out / f"report-{name}-{protocol}", True)
    if (VQA_DIR / "model.pt").exists():
        # Its baselines were measured on its own 5000-frame dataset (its report says so);
        # here it only answers the demo's frames, which it has never seen.
        results["committed/neutral"] = _evaluated(VQA_DIR, datasets["neutral"],
                                                  out / "report-committed-neutral", False)
    else:
        console.print(f"[yellow]no committed explainer at {VQA_DIR}: skipping its table[/]")
    return results


def _evaluated(model_dir: Path, data: Path, report: Path, baselines: bool) -> dict:
    from whydrive.vqa.evaluate import evaluate_vqa

    metrics = report / "metrics.json"
    if metrics.exists():
        res = json.loads(metrics.read_text())
    else:
        res = evaluate_vqa(model_dir, data, "test", report, baselines=baselines)
    res["report"] = str(report / "report.md")
    return res


def _print_tables(console: Console, results: dict[str, dict]) -> None:
    from whydrive.vqa.evaluate import CATEGORY_LABELS

    titles = (("paper/paper", "Table III (paper protocol, paper model)"),
              ("strong/neutral", "Neutral protocol: the demo's strong model (one answer "
                                 "head), trained on this demo's 800 town01 frames"),
              ("committed/neutral", "Neutral protocol: the committed explainer "
                                    "(models/vqa-town01: other drives, never town02) on this "
                                    "demo's fresh test frames"))
    for key, title in titles:
        if key not in results:
            continue
        res = results[key]
        t = Table(title=title)
        t.add_column("Action category")
        t.add_column("Correct / total", justify="right")
        for c, label in CATEGORY_LABELS.items():
            cc = res["per_category_counts"][c]
            t.add_row(label, f"{cc['correct']}/{cc['total']}")
        t.add_row("[bold]Total[/]", f"[bold]{res['correct']}/{res['n']}[/]")
        console.print(t)
        b = res.get("baselines")
        towns = ", ".join(f"{t} {a:.3f}" for t, a in res.get("per_town", {}).items())
        line = (f"accuracy {res['accuracy']:.3f} (95% CI {res['ci95'][0]:.3f}-"
                f"{res['ci95'][1]:.3f}; {towns}), ECE {res['ece']:.3f}")
        if b:
            line += (f"; baselines: question-only {b.get('question_only', float('nan')):.3f}, "
                     f"image-only {b.get('image_only', float('nan')):.3f}, majority "
                     f"{b.get('majority', float('nan')):.3f}")
        console.print(line)
        console.print(f"report: {res['report']}\n")


def run_demo(out: Path, seed: int = 0) -> int:
    import torch

    torch.set_flush_denormal(True)
    console = Console()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    driver = "agent" if (AGENT_DIR / "agent.json").exists() else "expert"
    if driver == "expert":
        console.print("[yellow]no committed agent at models/agent-town01: driving with the "
                      "expert[/]")
    console.rule("1. route")
    outcome = step_route(console, out, seed, driver)
    console.rule("2. drives")
    drives = step_drives(console, out, driver)
    console.rule("3. datasets")
    datasets = step_datasets(console, out, drives)
    console.rule("4. VQA: train and evaluate (with baselines); the committed explainer")
    results = step_vqa(console, out, datasets)
    console.rule("5. results")
    _print_tables(console, results)
    console.print(f"demo done in {time.perf_counter() - t0:.0f} s; everything is in {out}")
    model = "" if "committed/neutral" in results else f" --model {out / 'vqa-strong-neutral'}"
    console.print("open the passenger dashboard with:\n  .venv/bin/whydrive serve --town "
                  f"town02{model} --db {out / 'forensic.db'}")
    return 0 if outcome["outcome"] == "goal" else 1
