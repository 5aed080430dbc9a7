"""``findernet agent`` and ``findernet keys``: one robot of a fleet over Zenoh, and its signing keys."""

from __future__ import annotations

import sys
from pathlib import Path

from findernet.cli.experiments import inter_robot_detection
from findernet.cli.options import (
    BITS,
    COUNT,
    NON_NEGATIVE,
    SECONDS,
    add_model,
    add_precision,
    add_rerank,
    add_screen,
    add_submap,
    number,
    submap_config,
)


def register(commands, experiment, evaluate):
    _register_agent(commands)
    _register_keys(commands)


def _register_agent(commands):
    from findernet.multirobot.keyframes import INTER_ROBOT_DETECTION

    p = commands.add_parser(
        "agent",
        help="multi-robot agent over Zenoh: share keyframes, find and close inter-robot loops",
        description="Run one robot's agent (seed 7.5.3). It turns its own sequence into keyframes "
        "(canonicalization + quantized latent, about 1-2 kB each), publishes them on "
        "findernet/<robot>/keyframes/<id> (--publish), receives the other robots' keyframes, catches up on "
        "missed ones through their queryables, matches them against its own (--detect), closes loops on "
        "the decoded DEMs and publishes them on findernet/<robot>/loops. Peer mode on loopback by default "
        "with multicast scouting off: start one agent with --listen tcp/127.0.0.1:7447 and the others with "
        "--connect tcp/127.0.0.1:7447, or --connect a Zenoh router. Without --trust the exchange is "
        "unauthenticated; see docs/multirobot-security.md for signed messages (--key, --trust; keys from "
        "'findernet keys') and TLS with mutual authentication and access control (--zenoh-config).",
    )
    p.add_argument("--robot", required=True, help="this robot's id (1-32 of A-Z a-z 0-9 _ -), unique on the network")
    p.add_argument("--sequence", type=Path, default=None, help="this robot's KITTI-layout sequence folder")
    p.add_argument(
        "--publish",
        action="store_true",
        help="publish this robot's keyframes (those of --sequence, and serve those held in --state)",
    )
    p.add_argument("--detect", action="store_true", help="receive the others' keyframes and detect loops")
    p.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, repeatable (default tcp/127.0.0.1:0, loopback only, or the "
        "--zenoh-config file's)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="peer or router endpoint to connect to, repeatable (e.g. tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--mode",
        choices=["peer", "client"],
        default=None,
        help="Zenoh mode: peer (default) or client of a router given by --connect",
    )
    p.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="Zenoh json5 configuration (TLS certificates, mutual authentication, access control); "
        "--mode, --listen and --connect override its settings when given",
    )
    p.add_argument(
        "--key",
        type=Path,
        default=None,
        metavar="FILE",
        help="this robot's Ed25519 private key (findernet keys): sign every keyframe, manifest and loop",
    )
    p.add_argument(
        "--trust",
        type=Path,
        default=None,
        metavar="FILE",
        help="trust file (robot id -> public key): accept only messages signed by the robots it lists",
    )
    add_model(p)
    add_precision(p)
    p.add_argument("--bits", type=BITS, default=8, help="latent quantization bits on the wire, 1-8 (default 8)")
    p.add_argument(
        "--max-bytes",
        type=NON_NEGATIVE,
        default=2048,
        help="per-keyframe budget: quantize more coarsely (down to 1 bit) when a message would exceed "
        "it (default 2048; 0 = no budget)",
    )
    p.add_argument("--every", type=COUNT, default=1, help="one keyframe every N scans (default 1)")
    p.add_argument(
        "--period",
        type=SECONDS,
        default=0.0,
        help="seconds between own keyframes (default 0: as fast as the front-end runs)",
    )
    p.add_argument(
        "--threshold",
        type=number(),
        default=None,
        help="re-ranking distance at or below which a candidate is a loop when nothing is verified "
        "(--verify 0; default: the detector's calibrated one, for --rerank combined)",
    )
    p.add_argument(
        "--verified-threshold",
        type=number(),
        default=None,
        help="verification score (1 - DEM fitness + 0.05 per metre of offset) at or below which a "
        "verified candidate is closed (default 0.75, the inter-robot detector's)",
    )
    p.add_argument(
        "--top-k",
        type=COUNT,
        default=None,
        help="candidates re-ranked per keyframe, the best of --screen's screening (default "
        f"{INTER_ROBOT_DETECTION.top_k}, the inter-robot detector's)",
    )
    p.add_argument(
        "--verify",
        type=NON_NEGATIVE,
        default=None,
        help="best re-ranked candidates verified on their decoded DEMs (default "
        f"{INTER_ROBOT_DETECTION.verify}, the inter-robot detector's)",
    )
    add_rerank(p)
    add_screen(p)
    p.add_argument(
        "--max-closures", type=COUNT, default=3, help="closures tried per keyframe, best distances first (default 3)"
    )
    add_submap(p)  # centred: each keyframe is made once the scans after it have arrived (AgentOptions.keyframe_lag)
    p.add_argument(
        "--no-dyt-prior",
        action="store_true",
        help="find the closure yaw on the DEMs over the full circle instead of taking the DYT's",
    )
    p.add_argument(
        "--sync-period",
        type=number(positive=True),
        default=2.0,
        help="seconds between catch-up checks of the other robots' manifests (default 2)",
    )
    p.add_argument(
        "--catch-up-rate",
        type=number(positive=True),
        default=500.0,
        metavar="N",
        help="keyframes per second requested from one robot at most while catching up, in requests "
        "of at most 256 ids, one in flight per robot (default 500)",
    )
    p.add_argument("--duration", type=SECONDS, default=None, help="stop after this many seconds (default: never)")
    p.add_argument(
        "--state",
        type=Path,
        default=None,
        help="folder keeping every robot's keyframes across restarts (default: a temporary one)",
    )
    p.add_argument("--events", type=Path, default=None, help="append machine-readable events (JSON lines) here")
    p.add_argument("-v", "--verbose", action="store_true", help="also log every keyframe received and catch-up")
    p.set_defaults(func=_run_agent)


def _run_agent(args):
    import logging

    from findernet.errors import ConfigError
    from findernet.multirobot.agent import run_agent as start_agent
    from findernet.multirobot.keyframes import get_model

    if not (args.publish or args.detect):
        raise ConfigError("agent: give --publish, --detect or both")
    if args.publish and args.sequence is None and args.state is None:
        raise ConfigError(
            "agent: --publish needs --sequence (the keyframes to publish) or --state (a folder "
            "holding this robot's keyframes, to serve)"
        )
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
    )
    logging.getLogger("findernet.multirobot.agent").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    if args.trust is None:
        print(
            "findernet: warning: no --trust file: the multi-robot exchange is unauthenticated (any peer can "
            "publish as any robot)",
            file=sys.stderr,
        )
    agent = start_agent(_agent_options(args), get_model(args.model, args.weights, precision=args.precision))
    received = ", ".join(f"{r}: {len(agent.detector.known(r))}" for r in agent.detector.robots() if r != args.robot)
    print(
        f"agent {args.robot}: {len(agent.own_ids)} own keyframes; received {received or 'none'}; "
        f"{len(agent.loops)} loops; {agent.rejected} messages rejected; {agent.conflicts} conflicting copies; "
        f"{agent.detector.backlog} received keyframes still to match"
    )


def _agent_options(args):
    """AgentOptions from the parsed flags."""
    from findernet.multirobot.agent import AgentOptions

    return AgentOptions(
        robot=args.robot,
        sequence=args.sequence,
        publish=args.publish,
        detect=args.detect,
        mode=args.mode,
        listen=None if args.listen is None else tuple(args.listen),
        connect=None if args.connect is None else tuple(args.connect),
        zenoh_config=args.zenoh_config,
        key=args.key,
        trust=args.trust,
        bits=args.bits,
        max_bytes=args.max_bytes or None,
        period=args.period,
        every=args.every,
        sync_period=args.sync_period,
        catch_up_rate=args.catch_up_rate,
        duration=args.duration,
        state=args.state,
        events=args.events,
        detection=inter_robot_detection(args),
        dyt_prior=not args.no_dyt_prior,
        max_closures=args.max_closures,
        submap=submap_config(args),
    )


def _register_keys(commands):
    p = commands.add_parser(
        "keys",
        help="generate a robot's Ed25519 signing key and add its public key to a trust file",
        description="Write a new Ed25519 private key for a robot (PEM, mode 0600; an existing file is never "
        "overwritten) and print its public key; with --trust, also add or replace the robot's entry in that "
        "trust file (created when absent). Give the key to the robot's agent (--key) and the trust file to "
        "every agent (--trust). See docs/multirobot-security.md.",
    )
    p.add_argument("--robot", required=True, help="the robot's id (1-32 of A-Z a-z 0-9 _ -)")
    p.add_argument("--key", type=Path, required=True, metavar="FILE", help="private key file to create")
    p.add_argument("--trust", type=Path, default=None, metavar="FILE", help="trust file to add the public key to")
    p.set_defaults(func=_run_keys)


def _run_keys(args):
    from findernet.multirobot.signing import add_to_trust, generate_key, load_trust, public_key_text
    from findernet.multirobot.wire import check_robot_id

    robot = check_robot_id(args.robot)
    if args.trust is not None and args.trust.exists():
        load_trust(args.trust)  # a malformed trust file fails before any key is written
    public_key = public_key_text(generate_key(args.key).public_key())
    if args.trust is not None:
        add_to_trust(args.trust, robot, public_key)
    print(
        f"robot {robot}: private key {args.key} (mode 0600), public key {public_key}"
        + (f", added to {args.trust}" if args.trust is not None else "")
    )
