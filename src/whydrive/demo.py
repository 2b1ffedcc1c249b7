"""`make demo`: the end-to-end job on the embedded default.

Plans an A* route in town01, drives it (with the committed DDPG agent when it is there,
else the expert), and writes the bird's-eye picture of the route and the driven path.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from rich.console import Console

from whydrive.world.route import Route
from whydrive.world.town import Town

AGENT_DIR = Path(__file__).resolve().parents[2] / "models" / "agent-town01"


def _drive(town: Town, route: Route, driver: str):
    from whydrive.env.town_env import TownDriveEnv

    if driver == "agent":
        from whydrive.agent.policy import load_agent_policy

        make_policy, env_config = load_agent_policy(AGENT_DIR), None
    else:
        from whydrive.agent.expert import ExpertDriver

        env_config = None

        def make_policy(cfg):
            d = ExpertDriver(cfg)
            return d.act, d.reset

    env = TownDriveEnv(town, env_config)
    policy, reset = make_policy(env.config)
    obs, info = env.reset(seed=0, options={"route": route, "speed": 4.0})
    reset()
    path = [(info["x"], info["y"])]
    maneuvers = {}
    while True:
        obs, _, terminated, truncated, info = env.step(policy(obs))
        path.append((info["x"], info["y"]))
        maneuvers[info["maneuver"]] = maneuvers.get(info["maneuver"], 0) + 1
        if terminated or truncated:
            break
    return info, np.array(path), maneuvers, env.episode_reward


def run_demo(out: Path, seed: int = 0) -> int:
    console = Console()
    out.mkdir(parents=True, exist_ok=True)
    town = Town.named("town01")
    st = town.stats()
    console.print(f"[bold]town01[/]: {st['junctions']} T-junctions, {st['curves']} curves, "
                  f"{st['road_length_m'] / 1000:.2f} km of road, "
                  f"{sum(st['props'].values())} props")
    route = Route.random(town, np.random.default_rng(seed), min_m=600.0, max_m=1500.0)
    console.print(f"A* route: {route.length:.0f} m over {len(route.lanes)} lanes")
    driver = "agent" if (AGENT_DIR / "agent.zip").exists() else "expert"
    console.print(f"driving it with the {driver}" + (
        "" if driver == "agent" else " (no committed agent at models/agent-town01)"))
    info, path, maneuvers, reward = _drive(town, route, driver)

    import matplotlib.pyplot as plt

    from whydrive.sensors.birdseye import draw_town

    fig, ax = plt.subplots(figsize=(10, 8))
    draw_town(ax, town, route)
    ax.plot(path[:, 0], path[:, 1], color="black", lw=0.8, ls="--", zorder=7,
            label=f"driven by the {driver}")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"town01: route of {route.length:.0f} m, outcome {info['outcome']}")
    picture = out / "route.png"
    fig.savefig(picture, dpi=130, bbox_inches="tight")
    plt.close(fig)
    outcome = {"town": "town01", "driver": driver, "route_m": round(route.length, 1),
               "outcome": info["outcome"], "driven_m": round(info["progress_m"], 1),
               "time_s": round(info["t_s"], 1),
               "mean_speed_mps": round(info["progress_m"] / max(info["t_s"], 1e-6), 2),
               "episode_reward": round(reward, 1),
               "steps_per_maneuver": maneuvers, "birds_eye": str(picture)}
    (out / "outcome.json").write_text(json.dumps(outcome, indent=2))
    console.print_json(json.dumps(outcome))
    return 0 if info["outcome"] == "goal" else 1
