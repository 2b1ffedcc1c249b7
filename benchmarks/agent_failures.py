"""Prints JSON: what a driver saw and did in the last seconds of each route it failed.

Re-drives the given routes (route k is env seed k, as in `whydrive driver eval`, whose
`failed_routes` lists them) and, for each, reports its outcome, what it hit, and every
`--every`-th tick of its last `--seconds`: speed, the command (steering, throttle; below
zero brakes), the lateral offset and the hazards of its observation (`pedestrian`,
`walker`, `parked_car`, `lead_car`, `zebra`, the light and its stop line) as the env's
`info` gives them, and the hazard the agent's safety shield braked for (`shield`, null
where the actor's command stood).

    python benchmarks/agent_failures.py --model models/agent-traffic --town town02 \\
        --traffic busy --routes 13 64 73 [--no-shield]
"""

import argparse
import json
import math

HAZARDS = ("lead_car", "pedestrian", "walker", "parked_car", "zebra")


def _rounded(v):
    if isinstance(v, float):
        return round(v, 2) if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    return v


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--driver", default="agent", choices=("agent", "expert"))
    ap.add_argument("--model", default="models/agent-traffic")
    ap.add_argument("--town", default="town02")
    ap.add_argument("--traffic", default="busy", choices=("none", "light", "busy"))
    ap.add_argument("--routes", type=int, nargs="+", required=True)
    ap.add_argument("--seconds", type=float, default=1.5)
    ap.add_argument("--every", type=int, default=5, help="env steps between reported ones")
    ap.add_argument("--no-shield", action="store_true",
                    help="the agent's actor alone, without its safety shield")
    a = ap.parse_args()

    from whydrive.config import EnvConfig
    from whydrive.env.town_env import TownDriveEnv
    from whydrive.world.town import Town

    if a.driver == "expert":
        from whydrive.agent.expert import expert_policy as make_policy
    else:
        from whydrive.agent.policy import load_agent_policy

        make_policy = load_agent_policy(a.model, shield=not a.no_shield)
    env = TownDriveEnv(Town.named(a.town), EnvConfig(traffic=a.traffic))
    out = []
    try:
        policy, reset = make_policy(env.config)
        for seed in a.routes:
            obs, info = env.reset(seed=seed)
            reset()
            trace = []
            while True:
                act = policy(obs)
                obs, _, terminated, truncated, info = env.step(act)
                trace.append({"t_s": info["t_s"], "speed_mps": info["speed_mps"],
                              "steering": float(act[0]), "throttle": float(act[1]),
                              "d_m": info["d_m"], "in_junction": bool(info["in_junction"]),
                              "light": info.get("light_state"),
                              "stop_line_m": info.get("stop_line_m"),
                              "shield": getattr(getattr(policy, "__self__", None),
                                                "last_shield", None),
                              **{h: info.get(h) for h in HAZARDS}})
                if terminated or truncated:
                    break
            tail = [s for s in trace if s["t_s"] >= info["t_s"] - a.seconds]
            out.append({"route": seed, "outcome": info["outcome"],
                        "collision_with": info.get("collision_with"),
                        "last": [_rounded(s) for s in tail[::a.every]]})
    finally:
        env.close()
    print(json.dumps({"driver": a.driver, "model": a.model if a.driver == "agent" else None,
                      "shield": a.driver == "agent" and not a.no_shield,
                      "town": a.town, "traffic": a.traffic, "routes": out}))


if __name__ == "__main__":
    main()
