"""`whydrive driver eval` and `whydrive agent train`."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from whydrive.cli.app import TOWN_HELP, agent_app, driver_app
from whydrive.cli.checks import (
    _agent,
    _at_least,
    _choice,
    _default_agent,
    _fail,
    _out_dir,
    _removed_on_failure,
    _seed,
    _town,
)


@driver_app.command("eval")
def driver_eval(driver: str = typer.Option("expert", "--driver", help="expert or agent"),
                model: Path = typer.Option(None, "--model", show_default="models/agent-town01; "
                                           "in traffic models/agent-traffic",
                                           help="agent checkpoint directory"),
                town: str = typer.Option("town01", "--town", help=TOWN_HELP),
                routes: int = typer.Option(100, "--routes"),
                seed: int = typer.Option(0, "--seed"),
                traffic: str = typer.Option("none", "--traffic",
                                            help="none, light or busy: SUMO's cars, parked "
                                                 "cars, pedestrians and lights"),
                shield: bool = typer.Option(True, "--shield/--no-shield",
                                            help="agent: drive with the model's safety "
                                                 "shield (shield.json) where it has one; "
                                                 "--no-shield drives the actor alone"),
                as_json: bool = typer.Option(False, "--json", help="print JSON only")) -> None:
    """Drive N random routes and report success, departures, collisions and mean speed;
    in traffic also collisions by class, red-light violations, time over the speed limit,
    time stopped and the largest lateral acceleration (and, for an agent with a shield, how
    often the shield braked)."""
    _choice("--driver", driver, ("expert", "agent"))
    _at_least("--routes", routes, 1)
    _seed(seed)
    _choice("--traffic", traffic, ("none", "light", "busy"))
    the_town = _town(town)
    from whydrive.agent.evaluate import evaluate_driver
    from whydrive.config import EnvConfig

    if driver == "expert":
        from whydrive.agent.expert import expert_policy as make_policy
    else:
        # An agent trained without traffic reads the paper's state alone (AgentDriver).
        make_policy = _agent(model or _default_agent(traffic), shield)
    from rich.progress import Progress

    with Progress(transient=True, disable=as_json) as prog:
        task = prog.add_task(f"{driver} on {town}", total=routes)
        try:
            result = evaluate_driver(the_town, make_policy, routes, seed,
                                     EnvConfig(traffic=traffic),
                                     progress=lambda k, res: prog.advance(task))
        except ValueError as e:  # e.g. an agent trained for another env
            _fail(str(e))
    result["driver"] = driver
    typer.echo(json.dumps(result))


# ---- agent --------------------------------------------------------------------------------


@agent_app.command("train")
def agent_train(town: str = typer.Option("town01", "--town", help=TOWN_HELP),
                episodes: int = typer.Option(500, "--episodes"),
                seed: int = typer.Option(0, "--seed"),
                out: Path = typer.Option(Path("runs/agent"), "--out"),
                resume: bool = typer.Option(False, "--resume",
                                            help="continue from the checkpoint in --out"),
                traffic: str = typer.Option("none", "--traffic",
                                            help="none, light or busy: train in traffic "
                                                 "(the observation adds the hazards)"),
                init: Path = typer.Option(None, "--init",
                                          help="agent directory to start from (its weights "
                                               "for the paper's state)"),
                learning_starts: int = typer.Option(None, "--learning-starts",
                                                    help="random warm-up steps (default "
                                                         "1000; 0 with --init or demos)"),
                demo_steps: int = typer.Option(0, "--demo-steps",
                                               help="expert steps put in the replay buffer "
                                                    "first (DDPG from demonstrations)"),
                bc_steps: int = typer.Option(0, "--bc-steps",
                                             help="actor steps fitting the demonstrations"),
                critic_warmup_steps: int = typer.Option(0, "--critic-warmup-steps",
                                                        help="critic-only steps on the "
                                                             "demonstrations"),
                noise_sigma: float = typer.Option(0.2, "--noise-sigma",
                                                  help="exploration noise std"),
                bc_alpha: float = typer.Option(0.0, "--bc-alpha",
                                               help="with demos: TD3+BC's actor loss "
                                                    "(2.5), 0 for DDPG's"),
                dagger: bool = typer.Option(False, "--dagger",
                                            help="with --bc-alpha: the expert labels every "
                                                 "state the agent reaches (DAgger)"),
                net_arch: str = typer.Option("64,64", "--net-arch",
                                             help="hidden widths of actor and critic"),
                polish_steps: int = typer.Option(0, "--polish-steps",
                                                 help="after the last episode: actor steps "
                                                      "refitting the demonstrations"),
                polish_weight: float = typer.Option(10.0, "--polish-weight",
                                                    help="the polish weights each error "
                                                         "by 1 + W |error|"),
                polish_lr: float = typer.Option(3e-4, "--polish-lr",
                                                help="the polish's learning rate"),
                polish_ema: float = typer.Option(0.0, "--polish-ema",
                                                 help="end the polish on the moving average "
                                                      "of the actor's weights (decay)"),
                polish_rounds: int = typer.Option(0, "--polish-rounds",
                                                  help="with --dagger: DAgger rounds on the "
                                                       "polished actor"),
                polish_round_episodes: int = typer.Option(30, "--polish-round-episodes"),
                polish_round_steps: int = typer.Option(10000, "--polish-round-steps"),
                polish_fresh: bool = typer.Option(False, "--polish-fresh",
                                                  help="polish a re-initialised actor")
                ) -> None:
    """Train the DDPG agent (the paper's hyper-parameters) on random routes."""
    from whydrive.agent.train import (
        AGENT_JSON,
        TRAIN_STATE,
        AgentConfig,
        TrainingInterrupted,
        train_agent,
    )

    if town == "town02":
        _fail("--town town02 is the test town; nothing trains on it")
    _at_least("--episodes", episodes, 1)
    _seed(seed)
    _town(town)
    _out_dir("--out", out)
    if resume and not (out / TRAIN_STATE).is_file():
        _fail(f"--out {out}: no checkpoint ({TRAIN_STATE}) to resume from; leave out --resume "
              f"to start a new run")
    if not resume and (out / AGENT_JSON).exists():
        _fail(f"--out {out}: already holds a training run; add --resume to continue it or "
              f"choose another directory")
    if not resume and out.is_dir() and any(out.iterdir()):
        _fail(f"--out {out}: holds files but no training run; expected a new or empty "
              f"directory")
    _choice("--traffic", traffic, ("none", "light", "busy"))
    if init is not None:
        _agent(init)  # refuses anything that is not an agent directory, in one line
    starts = learning_starts if learning_starts is not None else (
        0 if init or demo_steps else 1000)
    _at_least("--learning-starts", starts, 0)
    for flag, v in (("--demo-steps", demo_steps), ("--bc-steps", bc_steps),
                    ("--polish-steps", polish_steps), ("--polish-rounds", polish_rounds),
                    ("--polish-round-episodes", polish_round_episodes),
                    ("--polish-round-steps", polish_round_steps),
                    ("--critic-warmup-steps", critic_warmup_steps)):
        _at_least(flag, v, 0)
    try:
        widths = tuple(int(w) for w in net_arch.split(","))
    except ValueError:
        _fail(f"--net-arch {net_arch!r}: expected widths separated by commas, e.g. 256,256")
    try:
        config = AgentConfig(town=town, episodes=episodes, seed=seed, traffic=traffic,
                             net_arch=widths, dagger=dagger, polish_steps=polish_steps,
                             polish_weight=polish_weight, polish_lr=polish_lr,
                             polish_ema=polish_ema, polish_fresh=polish_fresh,
                             polish_rounds=polish_rounds,
                             polish_round_episodes=polish_round_episodes,
                             polish_round_steps=polish_round_steps,
                             init_from=str(init) if init else None, learning_starts=starts,
                             demo_steps=demo_steps, bc_steps=bc_steps,
                             critic_warmup_steps=critic_warmup_steps,
                             noise_sigma=noise_sigma, bc_alpha=bc_alpha)
    except ValueError as e:
        _fail(str(e))
    # A run that wrote a checkpoint is kept, failed or not: it can be resumed.
    with _removed_on_failure(out, keep=lambda: (out / TRAIN_STATE).exists()):
        try:
            path = train_agent(config, out, resume=resume)
        except TrainingInterrupted as e:
            typer.echo(str(e), err=True)
            raise typer.Exit(130) from None
        except (ValueError, FileExistsError, FileNotFoundError) as e:
            _fail(str(e))
    typer.echo(f"checkpoint in {path}")


@agent_app.command("shield")
def agent_shield(model: Path = typer.Option(..., "--model", help="agent directory"),
                 off: bool = typer.Option(False, "--off", help="remove the shield"),
                 standoff_m: float = typer.Option(None, "--standoff-m", show_default="1.5",
                                                  help="stop this far short of a hazard"),
                 trigger_mps2: float = typer.Option(None, "--trigger-mps2",
                                                    show_default="2.0",
                                                    help="act only where stopping needs "
                                                         "at least this deceleration"),
                 headroom: float = typer.Option(None, "--headroom", show_default="1.25",
                                                help="brake for this multiple of the "
                                                     "deceleration needed (at least 1)"),
                 conflict_s: float = typer.Option(None, "--conflict-s", show_default="1.0",
                                                  help="a walker meets the car when their "
                                                       "times in its path come this close"),
                 path_margin_m: float = typer.Option(None, "--path-margin-m",
                                                     show_default="0.3",
                                                     help="the car's swept width beyond its "
                                                          "half width")) -> None:
    """Give an agent its safety shield (automatic emergency braking on its observation,
    `whydrive.agent.shield`), written as shield.json in its directory; every driver of that
    directory (eval, drive, serve, the causes) then drives with it. Settings not given keep
    the directory's shield's (the defaults where it has none). --off removes it."""
    import dataclasses

    from whydrive.agent.policy import AgentDriver
    from whydrive.agent.shield import (
        SHIELD_JSON,
        ShieldConfig,
        read_shield,
        shield_problem,
        write_shield,
    )

    try:
        AgentDriver(model, shield=False)  # a loadable agent, or its one-line error
        base = read_shield(model) or ShieldConfig()
    except ValueError as e:
        _fail(str(e))
    if off:
        (model / SHIELD_JSON).unlink(missing_ok=True)
        typer.echo(f"{model}: no shield")
        return
    given = {"standoff_m": standoff_m, "trigger_mps2": trigger_mps2, "headroom": headroom,
             "conflict_s": conflict_s, "path_margin_m": path_margin_m}
    cfg = dataclasses.replace(base, **{k: v for k, v in given.items() if v is not None})
    problem = shield_problem(cfg)
    if problem is not None:
        _fail(f"--{problem[0].replace('_', '-')} {problem[1]}")
    path = write_shield(model, cfg)
    typer.echo(f"shield in {path}")
