"""The `hunt` command line: `sim` (in-process), `up` (processes over Zenoh), `world`, `agent`,
`router`, `credentials`, and the recording tools `record`, `report`, `plot`, `mcap recover`.

Exit status: 0 success, 2 bad usage, scenario or recording (one line "hunt: error: ..." on
stderr), 1 an output file could not be written, 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from agent.scenario import ScenarioError
from tools.scenario_files import BUILTINS, load_scenario

MAX_ITEMS_ROBOTS = 4096  # agent.protocol.MAX_ITEMS: no message lists more robots than that

PROG = "hunt"
# summary keys printed first and last; everything else keeps summarize()'s order in between
FIRST_KEYS = ("scenario", "robots", "seed", "duration_s", "steps", "clock", "window_s")
LAST_KEYS = ("startup_s", "wall_s", "realtime_factor")


class UsageError(Exception):
    """A command-line error (argparse's or ours), printed as one line with exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(message)


def _scenario_args(p: argparse.ArgumentParser, optional: bool = False) -> None:
    p.add_argument(
        "scenario",
        metavar="SCENARIO",
        nargs="?" if optional else None,
        help=f"a built-in scenario ({', '.join(BUILTINS)}) or the path of a .toml scenario file"
        + (" (optional: without it the recording holds no scenario and `hunt report` cannot "
           "summarize it)" if optional else ""),
    )
    p.add_argument(
        "--robots",
        type=int,
        metavar="N",
        help="number of robots at t = 0 (sets run.robots; default: the scenario's value); "
        "robots beyond initial.robots start by the seeded spawn rule",
    )
    p.add_argument(
        "--duration",
        type=float,
        metavar="S",
        help="simulated time in seconds (sets run.duration_s; default: the scenario's value)",
    )
    p.add_argument(
        "--seed",
        type=int,
        metavar="K",
        help="random seed, >= 0 (sets run.seed; default: the scenario's value)",
    )
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="TABLE.KEY=VALUE",
        help="override one scenario value, e.g. --set control.kp=4 or "
        "--set 'run.window_s=[50, 100]'; VALUE is read as TOML, else as a bare string; "
        "repeatable (default: none)",
    )


def _output_args(p: argparse.ArgumentParser, plots: bool = True) -> None:
    p.add_argument(
        "--json",
        action="store_true",
        help="print the summary as one JSON object on stdout instead of a table (default: table)",
    )
    if plots:
        p.add_argument(
            "--plots",
            metavar="DIR",
            help="also write the figures into DIR, created if missing, and list them on stderr (default: no figures)",
        )
    p.add_argument(
        "--trajectory",
        metavar="FILE.npz",
        help="also save the true states (t, robots, target) as a NumPy .npz file "
        "(default: not saved)",
    )


def _run_args(p: argparse.ArgumentParser, connect: bool = True) -> None:
    if connect:
        p.add_argument(
            "--connect",
            metavar="ENDPOINT",
            default="tcp/127.0.0.1:7447",
            help="the router's endpoint (default: tcp/127.0.0.1:7447)",
        )
    p.add_argument(
        "--run",
        metavar="NAME",
        default=None if not connect else "hunt",
        help="run name: every key is under hunt/NAME/, so runs on one router stay apart "
        + ("(default: hunt)" if connect else "(default: SCENARIO-PID-TIME)"),
    )


def _auth_args(p: argparse.ArgumentParser) -> None:
    """Credentials for a router with access control (docs/SECURITY.md)."""
    p.add_argument(
        "--user",
        metavar="NAME",
        help="zenoh user name for a router with access control: world, recorder, robot-<id> or "
        "robot (default: $HUNT_ZENOH_USER; none: no credentials)",
    )
    p.add_argument(
        "--password-file",
        metavar="FILE",
        help="file whose first line is the user's password (default: $HUNT_ZENOH_PASSWORD, else "
        "the file $HUNT_ZENOH_PASSWORD_FILE); there is no password option: a command line is "
        "visible to every user of the machine",
    )
    p.add_argument(
        "--insecure",
        action="store_true",
        help="allow --connect tcp/ADDRESS to an address of another host (default: refused: such a "
        "link carries every message in clear; connect to the router of this host)",
    )


def _local_address(host: str) -> bool:
    """True for a loopback address or one of this host's own (it can be bound here)."""
    import ipaddress
    import socket

    if _is_loopback(host):
        return True
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False
    try:
        with socket.socket(socket.AF_INET6 if ip.version == 6 else socket.AF_INET) as s:
            s.bind((str(ip), 0))
        return True
    except OSError:
        return False


def _check_client_link(args: argparse.Namespace) -> None:
    """A world, agent or recorder talks to the router of its own host (README "Several
    machines"): a plain tcp/ link to an address of another host carries every message in clear,
    so it needs --insecure. A host name is taken as given (compose's service names are names)."""
    from tools.launcher import endpoint_address

    ep = args.connect
    if not ep.startswith("tcp/") or getattr(args, "insecure", False):
        return
    try:
        host, _ = endpoint_address(ep, ("tcp", "tls"))
    except ValueError:
        return  # zenoh says what is wrong with it
    try:
        import ipaddress

        ipaddress.ip_address(host)
    except ValueError:
        return
    if not _local_address(host):
        raise UsageError(f"--connect {ep}: {host} is not an address of this host, and a plain tcp/ link to "
                         "another host carries every message, truth and passwords included, in clear; connect "
                         "to the router of this host (routers link with tls/, README \"Several machines\") "
                         "or pass --insecure")


def _apply_credentials(args: argparse.Namespace) -> None:
    """--user / --password-file into the environment that agent.transport.open_session reads,
    checked here so a bad combination is a usage error, not a traceback in a node."""
    from agent.transport import ENV_PASSWORD, ENV_PASSWORD_FILE, ENV_USER, CredentialsError, credentials_from_env

    if args.user is not None:
        os.environ[ENV_USER] = args.user
    if args.password_file is not None:
        os.environ.pop(ENV_PASSWORD, None)
        os.environ[ENV_PASSWORD_FILE] = args.password_file
    try:
        credentials_from_env()
    except CredentialsError as e:
        raise UsageError(str(e)) from None


def _id_from_user(args: argparse.Namespace) -> None:
    """A robot-<i> user can join as robot i only (the router's ACL allows its join query on
    world/join/<i> alone): --id defaults to i, and another --id is a usage error."""
    from agent.transport import ENV_USER
    from tools.acl import AclError, user_role

    user = os.environ.get(ENV_USER, "")
    try:
        role, rid = user_role(user) if user else (None, None)
    except AclError:
        return  # a user name this build does not know: the router decides
    if role != "robot" or rid is None:
        return
    if args.id is None:
        args.id = rid
    elif args.id != rid:
        raise UsageError(f"--id {args.id}: user {user!r} may join as robot {rid} only "
                         f"(use --id {rid}, or that robot's credentials)")


def _clock_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="lockstep: the world waits for every robot's command each tick (deterministic); "
        "realtime: the world ticks on wall time and holds late commands (default: lockstep)",
    )
    p.add_argument(
        "--deadline-s",
        type=float,
        default=1.0,
        metavar="S",
        help="lockstep: wall-clock wait for a robot's command before it counts as late "
        "(default: 1.0)",
    )
    p.add_argument(
        "--rate",
        type=float,
        default=1.0,
        metavar="X",
        help="realtime: simulated seconds per wall second (default: 1.0)",
    )


LIVE_DEFAULT = "127.0.0.1:8765"  # tools.live.DEFAULT, the Foxglove app's default connection


def _live_args(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--live",
        metavar="[HOST:]PORT",
        nargs="?",
        const=LIVE_DEFAULT,
        default=None,
        help=f"serve the run live{what} over the Foxglove WebSocket protocol on HOST:PORT "
        f"(HOST default 127.0.0.1; --live alone: {LIVE_DEFAULT}, the Foxglove app's default "
        "connection): the recording's scene, transforms and log channels plus /live/metrics "
        "(distances, encirclement and estimate errors, late commands); a port in use is an "
        "error before anything starts (default: off)",
    )
    p.add_argument(
        "--live-rate",
        type=float,
        default=20.0,
        metavar="HZ",
        help="with --live: at most HZ ticks a second per channel (the messages of one tick "
        "count once; deletions always pass), the rest dropped, never queued (default: 20)",
    )


def _quiet_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--quiet",
        action="store_true",
        help=f"no status line (default: when stderr is a terminal, one self-updating line of {what}, "
        "redrawn 4 times a second; else the same as a plain line every 10 s of wall time)",
    )


def _status(args: argparse.Namespace, prefix: str):
    """(StatusLine, StderrRelay or None) of a command: on a terminal the relay carries every
    other stderr line (children included) around the line; --quiet: a disabled line."""
    from tools.status import StatusLine, StderrRelay

    if getattr(args, "quiet", False):
        return StatusLine(enabled=False), None
    if sys.stderr.isatty():
        relay = StderrRelay() if prefix == "hunt up: " else None
        if relay is None:
            return StatusLine(sys.stderr, tty=True), None
        status = StatusLine(sys.stderr, tty=True, fd=relay.term)
        relay.start(status)
        return status, relay
    return StatusLine(sys.stderr, tty=False, prefix=prefix), None


def _check_live(args: argparse.Namespace) -> None:
    """--live [HOST:]PORT parses and its port is free, else a UsageError (exit 2) before anything runs."""
    if getattr(args, "live", None) is None:
        return
    _positive("--live-rate", args.live_rate)
    from tools.launcher import port_in_use
    from tools.live import parse_address

    try:
        host, port = parse_address(args.live)
    except ValueError as e:
        raise UsageError(f"--live: {e}") from None
    shown = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
    try:
        busy = port != 0 and port_in_use(f"tcp/{shown}")
    except OSError as e:
        raise UsageError(f"--live {shown}: cannot listen there ({e.strerror or e})") from None
    if busy:
        raise UsageError(f"--live {shown}: address in use (another live view? pick a PORT with --live PORT)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog=PROG,
        description="Decentralized car-like multi-robot pursuit (follow, hunt, cover).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    order = (
        "Overrides apply in this order: the scenario file, each --set, then --robots, "
        "--duration and --seed."
    )
    sim = sub.add_parser(
        "sim",
        help="run a scenario in one process (no network) and print its metrics",
        description="Run SCENARIO in one process with no network and print a summary of its "
        "metrics. " + order,
    )
    _scenario_args(sim)
    _output_args(sim)
    _quiet_arg(sim, "simulated time, robots, real-time factor and encirclement error")
    sim.set_defaults(func=cmd_sim)

    up = sub.add_parser(
        "up",
        help="run a scenario as separate processes over Zenoh (router, world, N agents)",
        description="Start a router, the world and one agent process per robot on this machine, "
        "wait for the run to end, print the same summary as `hunt sim` and end every process. "
        + order,
    )
    _scenario_args(up)
    _output_args(up)
    _clock_args(up)
    up.add_argument(
        "--listen",
        metavar="ENDPOINT",
        help="the router's endpoint (default: a free port on 127.0.0.1, printed on stderr)",
    )
    _run_args(up, connect=False)
    rec = up.add_mutually_exclusive_group()
    rec.add_argument(
        "--record",
        metavar="FILE.mcap",
        help="record the run into FILE.mcap (default: runs/<timestamp>-<scenario>.mcap)",
    )
    rec.add_argument("--no-record", action="store_true",
                     help="do not start the recorder (default: record)")
    _live_args(up, " (from its recorder)")
    _quiet_arg(up, "simulated time, live robots, real-time factor, late commands and encirclement error")
    up.add_argument("--no-auth", action="store_true",
                    help="run the router without authentication and access control, so agents from "
                    "another shell can join (default: every process gets its own random "
                    "credentials and the router enforces the ACL of docs/SECURITY.md)")
    up.set_defaults(func=cmd_up)

    world = sub.add_parser(
        "world",
        help="the world process: physics, target, sensors, radio medium, clock, membership",
        description="Run the world of SCENARIO: it waits for run.robots agents to join, "
        "then ticks until run.duration_s. " + order,
    )
    _scenario_args(world)
    _clock_args(world)
    _run_args(world)
    _auth_args(world)
    world.add_argument("--max-misses", type=int, default=3, metavar="N",
                       help="lockstep: drop a robot after N missed deadlines in a row (default: 3)")
    world.add_argument("--start-timeout-s", type=float, default=60.0, metavar="S",
                       help="give up if the robots have not joined within S seconds (default: 60)")
    world.set_defaults(func=cmd_world)

    agent = sub.add_parser(
        "agent",
        help="one robot process: its EKFs and controller, joined to a running world",
        description="Join the world of run NAME through the router and drive one robot until "
        "the run ends. The robot sees only its own sense messages.",
    )
    agent.add_argument("--id", type=int, default=None, metavar="N",
                       help="ask for robot id N (refused if in use; default: i for user robot-<i>, "
                       "else the world assigns one)")
    _run_args(agent)
    _auth_args(agent)
    agent.add_argument("--join-timeout-s", type=float, default=30.0, metavar="S",
                       help="give up if no world answers within S seconds (default: 30)")
    agent.add_argument("--world-timeout-s", type=float, default=10.0, metavar="S",
                       help="exit if the world is silent for S seconds during the run (default: 10)")
    agent.add_argument("--world-grace-s", type=float, default=1.0, metavar="S",
                       help="after the world's liveliness token vanished while this agent's router is "
                       "still there, wait S seconds for it to come back before exiting (the world left); "
                       "on a host other than the world's, a link between the routers that goes down "
                       "looks the same: set S (and --world-timeout-s) above the longest outage to "
                       "ride it out and re-join (default: 1)")
    agent.set_defaults(func=cmd_agent)

    router = sub.add_parser(
        "router",
        help="a zenoh router (a Python session in router mode; no zenohd needed)",
        description="Run a zenoh router listening on ENDPOINT until SIGTERM or Ctrl-C. With --connect "
        "it also links to other routers (a mesh of hosts; README \"Several machines\"), retrying while "
        "one is away. With --dictionary, every router of the mesh takes the same dictionary and "
        "--run, links between routers are tls/ with certificates of `hunt credentials --router`, "
        "and the connecting router presents --user router --password-file FILE.",
    )
    router.add_argument("--listen", metavar="ENDPOINT", action="append",
                        help="endpoint to listen on, tcp/HOST:PORT or tls/HOST:PORT (needs --tls-*); "
                        "repeatable, e.g. tcp/127.0.0.1:7447 for the host's own processes and "
                        "tls/ADDRESS:7448 for the other routers (default: tcp/127.0.0.1:7447)")
    router.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                        help="another router to link to, tls/HOST:PORT (a tcp/ endpoint of another "
                        "host needs --insecure); repeatable; retried while it is away (default: none)")
    router.add_argument("--dictionary", metavar="FILE",
                        help="usrpwd dictionary, one user:password per line (users world, recorder, "
                        "launcher, robot, robot-<id>, router): refuse sessions without valid credentials "
                        "and enforce the default-deny ACL of docs/SECURITY.md (default: no "
                        "authentication, no access control)")
    router.add_argument("--run", metavar="NAME", default="*",
                        help="with --dictionary: the run the ACL admits, keys hunt/NAME/**; a NAME "
                        "(not '*') also gets this router's link changes on hunt/NAME/log/router "
                        "(default: '*', every run)")
    router.add_argument("--user", metavar="NAME",
                        help="with --connect and --dictionary: the user this router presents to the "
                        "routers it links to; must be 'router' (default: $HUNT_ZENOH_USER)")
    router.add_argument("--password-file", metavar="FILE",
                        help="file whose first line is that user's password (default: "
                        "$HUNT_ZENOH_PASSWORD, else the file $HUNT_ZENOH_PASSWORD_FILE)")
    router.add_argument("--tls-ca", metavar="FILE",
                        help="for tls/ endpoints: the run's CA certificate (DIR/tls/ca.pem of hunt "
                        "credentials); the only CA this router trusts")
    router.add_argument("--tls-cert", metavar="FILE",
                        help="for tls/ endpoints: this router's certificate (DIR/tls/NAME.pem), shown "
                        "when listening and when connecting (mutual TLS)")
    router.add_argument("--tls-key", metavar="FILE", help="for tls/ endpoints: its private key (DIR/tls/NAME.key)")
    router.add_argument("--insecure", action="store_true",
                        help="allow a --connect tcp/ link to another host (only without --dictionary): "
                        "every message, truth included, crosses the network in clear (default: "
                        "refused; use tls/)")
    router.add_argument("--exit-after-run", action="store_true",
                        help="end by itself when run --run is over: status 0 once the world's clock "
                        "said done and every participant (world, recorder, robots) left, 1 if the "
                        "world left before it was done (default: run until SIGTERM)")
    router.add_argument("--max-robots", type=int, default=None, metavar="N",
                        help="size bounds: every message of the run may be as large as its largest "
                        "legitimate message in a run of N robots, times 2 (default: 256; "
                        "docs/RELIABILITY.md lists the bytes per key family)")
    router.add_argument("--max-rate", type=float, default=None, metavar="HZ",
                        help="rate bound: two messages of one session on a robot's actuate "
                        "key at least 1/HZ apart, what comes sooner is cut (default: 20000, "
                        "far above the one a tick a robot sends)")
    router.add_argument("--no-limits", action="store_true",
                        help="no size or rate bounds (default: bounds on, what they cut is counted "
                        "and reported on stderr and in the run's log)")
    router.set_defaults(func=cmd_router)

    creds = sub.add_parser(
        "credentials",
        help="make random credentials for a router with access control (compose, several shells)",
        description="Create DIR (mode 0700) with the router's dictionary DIR/users and one "
        "password file per user, DIR/world, DIR/recorder, DIR/launcher, DIR/robot (role-level: "
        "any robot id), DIR/router (links between routers) and DIR/robot-0 .. DIR/robot-<N-1>, all "
        "mode 0600; with --router, also DIR/tls/: a CA made for these credentials (its key is "
        "deleted once it signed) and one certificate per router. Then: hunt router "
        "--dictionary DIR/users; hunt agent --id 0 --user robot-0 --password-file DIR/robot-0.",
    )
    creds.add_argument("--router", metavar="NAME=HOST[,HOST...]", action="append", default=[],
                       help="also make router NAME's TLS certificate, valid for the HOSTs (IP addresses "
                       "or names) the other routers connect to: DIR/tls/NAME.pem and NAME.key, and "
                       "DIR/tls/ca.pem; repeatable (needs the openssl command; default: no TLS)")
    creds.add_argument("dir", metavar="DIR", help="the directory to create (must not exist)")
    creds.add_argument("--robots", type=int, default=4, metavar="N",
                       help="per-robot users robot-0 .. robot-<N-1> (default: 4)")
    creds.add_argument("--for-compose", action="store_true",
                       help="files mode 0644 instead of 0600, readable by any container user that "
                       "gets one mounted; DIR stays 0700. For your own credentials in compose: "
                       "docker compose -f compose.yaml -f docker/compose.secrets-dir.yaml up copies "
                       "them into the stack's secret volumes (default: 0600)")
    creds.set_defaults(func=cmd_credentials)
    _recording_parsers(sub)
    return parser


def _recording_parsers(sub) -> None:
    record = sub.add_parser(
        "record",
        help="record a run (hunt/NAME/**) into an MCAP file, with Foxglove channels",
        description="Subscribe to every message of run NAME (truth included) and write them to "
        "FILE.mcap (zstd chunks of at most 64 KiB, indexed; JSON channels with JSON Schemas; "
        "Foxglove scene, transforms and log channels). SCENARIO and its overrides, as given to "
        "`hunt world`, are stored in the file's metadata for `hunt report`. Ends shortly after "
        "the world says the run is done, when the world leaves, or on SIGTERM/Ctrl-C, always "
        "with a complete file.",
    )
    record.add_argument("file", metavar="FILE.mcap", help="the recording to write (overwritten)")
    _scenario_args(record, optional=True)
    _run_args(record)
    _auth_args(record)
    record.add_argument("--clock", choices=("lockstep", "realtime"), default=None,
                        help="the world's clock, stored in the metadata (default: unknown)")
    record.add_argument("--grace-s", type=float, default=0.5, metavar="S",
                        help="keep recording S wall seconds after the run is done (default: 0.5)")
    record.add_argument("--flush-interval-s", type=float, default=1.0, metavar="S",
                        help="close a chunk at the latest S seconds after its first message, so a "
                        "killed recorder loses at most that much (default: 1.0)")
    _live_args(record, "")
    record.set_defaults(func=cmd_record)

    report = sub.add_parser(
        "report",
        help="the summary of a recorded run (the same numbers as `hunt sim` / `hunt up`)",
        description="Print the summary of the run recorded in FILE.mcap, computed from the file "
        "only, with the code of `hunt sim` and `hunt up`.",
    )
    report.add_argument("file", metavar="FILE.mcap", help="a recording of `hunt record` / `hunt up`")
    _output_args(report, plots=False)
    report.set_defaults(func=cmd_report)

    plot = sub.add_parser(
        "plot",
        help="the figures of a recorded run (as `hunt sim --plots`), optionally a GIF",
        description="Write the figures of `hunt sim --plots` for the run recorded in FILE.mcap.",
    )
    plot.add_argument("file", metavar="FILE.mcap", help="a recording of `hunt record` / `hunt up`")
    plot.add_argument("--out", metavar="DIR", required=True, help="directory of the PNGs (created)")
    plot.add_argument("--animate", action="store_true", help="also write DIR/run.gif (default: no GIF)")
    _quiet_arg(plot, "--animate's frames done / total")
    plot.set_defaults(func=cmd_plot)

    mcap = sub.add_parser("mcap", help="MCAP file tools (recover)",
                          description="MCAP file tools.")
    tools_sub = mcap.add_subparsers(dest="mcap_command", metavar="TOOL", required=True)
    recover = tools_sub.add_parser(
        "recover",
        help="rebuild an indexed file from one cut short (recorder killed, disk full)",
        description="Copy every complete chunk and every metadata record of IN, an MCAP file that "
        "may be cut short, into OUT, a complete indexed MCAP file.",
    )
    recover.add_argument("input", metavar="IN", help="the damaged or cut-short MCAP file")
    recover.add_argument("output", metavar="OUT", help="the file to write (not IN)")
    recover.set_defaults(func=cmd_mcap_recover)


# --------------------------------------------------------------------------------- output


def _jsonable(value: Any) -> Any:
    """Plain JSON types: numpy scalars/arrays -> Python, tuples -> lists, NaN/inf -> None."""
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def order_summary(summary: dict) -> dict:
    """`summary` with FIRST_KEYS first, LAST_KEYS last, the rest in their order between."""
    first = {k: summary[k] for k in FIRST_KEYS if k in summary}
    last = {k: summary[k] for k in LAST_KEYS if k in summary}
    middle = {k: v for k, v in summary.items() if k not in first and k not in last}
    return {**first, **middle, **last}


def _format_value(value: Any) -> str:
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        value = value.tolist()
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_format_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_format_value(v)}" for k, v in value.items()) + "}"
    return str(value)


def _flatten(d: dict, prefix: str = "") -> list[tuple[str, Any]]:
    rows = []
    for key, value in d.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            rows.extend(_flatten(value, f"{name}."))
        else:
            rows.append((name, value))
    return rows


def format_summary(summary: dict) -> str:
    """One aligned line per metric; nested dicts as "a.b", floats to 4 significant digits."""
    rows = _flatten(summary)
    width = max((len(name) for name, _ in rows), default=0)
    return "\n".join(f"{name:<{width}}  {_format_value(value)}" for name, value in rows)


# ------------------------------------------------------------------------------- commands


def _load(args: argparse.Namespace):
    return load_scenario(
        args.scenario, sets=args.sets, robots=args.robots, duration=args.duration, seed=args.seed
    )


def _writable_dir(flag: str, path: str) -> None:
    """DIR of an output flag: created if missing, and a file can be made in it; else a
    UsageError naming the flag (before any run starts)."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        raise UsageError(f"{flag} {path}: cannot write there ({e.strerror or e})") from None


def _writable_file(flag: str, path: str, make_parent: bool = False) -> None:
    """FILE of an output flag: not a directory, in a folder that exists (or `make_parent`)
    and takes a new file; else a UsageError naming the flag (before any run starts)."""
    target = Path(path)
    if target.is_dir():
        raise UsageError(f"{flag} {path}: is a directory, not a file")
    parent = target.parent
    try:
        if make_parent:
            parent.mkdir(parents=True, exist_ok=True)
        elif not parent.is_dir():
            raise UsageError(f"{flag} {path}: the folder {parent} does not exist")
        with tempfile.TemporaryFile(dir=parent):
            pass
        if target.exists() and not os.access(target, os.W_OK):
            raise UsageError(f"{flag} {path}: the file exists and is not writable")
    except OSError as e:
        raise UsageError(f"{flag} {path}: cannot write there ({e.strerror or e})") from None


def _check_outputs(args: argparse.Namespace) -> None:
    """Every output path of the command line is writable, checked before anything runs."""
    if getattr(args, "plots", None):
        _writable_dir("--plots", args.plots)
    if getattr(args, "trajectory", None):
        _writable_file("--trajectory", args.trajectory)
    if getattr(args, "record", None):
        _writable_file("--record", args.record, make_parent=True)


def _warn_window(scenario) -> None:
    """One warning when the run ends before (or inside) its evaluation window run.window_s."""
    run = scenario.run
    w0, w1 = run.window_s
    if run.duration_s >= w1:
        return
    if run.duration_s <= w0:
        what = f"before its evaluation window run.window_s = [{w0:g}, {w1:g}] s: the window metrics will be '-'"
    else:
        what = (f"inside its evaluation window run.window_s = [{w0:g}, {w1:g}] s: the window metrics cover "
                f"[{w0:g}, {run.duration_s:g}] s only")
    fit = f"{max(0.0, run.duration_s / 2):g}, {run.duration_s:g}"
    print(f"{PROG}: warning: the run ends at {run.duration_s:g} s, {what}; set the window with "
          f"--set 'run.window_s=[{fit}]' or run longer with --duration {w1:g}", file=sys.stderr, flush=True)


def _positive(name: str, value: float) -> None:
    if not (value > 0 and math.isfinite(value)):
        raise UsageError(f"{name} must be > 0, got {value}")


def _finish(args: argparse.Namespace, scenario, log, wall_s: float, extra: dict | None = None) -> int:
    """Summary, --trajectory, --plots and printing, shared by `sim` and `up`."""
    from tools.metrics import summarize

    steps = len(log.t) - 1
    # a run cut short (`hunt report` of an incomplete file, a world that died): the steps,
    # duration and window it holds, not the scenario's
    cut_short = 0 <= steps < scenario.run.steps
    if cut_short:
        log = window_held(log)
    summary = dict(summarize(log))
    duration_s = float(log.t[-1]) if cut_short else scenario.run.duration_s
    summary["duration_s"] = duration_s
    summary["steps"] = steps
    summary.update(extra or {})
    summary["wall_s"] = wall_s
    summary["realtime_factor"] = duration_s / wall_s if wall_s > 0 else math.inf
    summary = order_summary(summary)

    status = 0
    if args.trajectory:
        try:
            log.save_trajectory(args.trajectory)
        except OSError as e:
            print(
                f"{PROG}: error: cannot write trajectory {args.trajectory}: {e.strerror}",
                file=sys.stderr,
            )
            status = 1
    if getattr(args, "plots", None):
        from tools.plots import write_figures

        try:
            Path(args.plots).mkdir(parents=True, exist_ok=True)
            wrote_files(PROG, args.plots, write_figures(log, args.plots))
        except OSError as e:
            print(
                f"{PROG}: error: cannot write figures to {args.plots}: {e.strerror}",
                file=sys.stderr,
            )
            status = 1

    if args.json:
        print(json.dumps(_jsonable(summary)))
    else:
        print(format_summary(summary))
    return status


def window_held(log):
    """`log` with its window cut at its last tick when that falls inside the window: the
    window metrics of a run cut short then name the window they cover. Unchanged otherwise
    (a window after the last tick stays: its metrics are None)."""
    from dataclasses import replace

    t_end = float(log.t[-1])
    w0, w1 = log.window_s
    return replace(log, window_s=(w0, t_end)) if w0 <= t_end < w1 else log


def wrote_files(prog: str, out_dir, paths) -> None:
    """One stderr line naming the folder and every file written into it."""
    names = ", ".join(Path(p).name for p in paths)
    print(f"{prog}: wrote {len(paths)} files to {out_dir}: {names}", file=sys.stderr)


def cmd_sim(args: argparse.Namespace) -> int:
    scenario = _load(args)
    _check_outputs(args)
    _warn_window(scenario)
    from tools.sim import run  # imported only once the scenario is valid

    status, _ = _status(args, "hunt sim: ")
    start = time.perf_counter()
    try:
        log = run(scenario, status=status)
    finally:
        status.close()
    wall_s = time.perf_counter() - start
    return _finish(args, scenario, log, wall_s)


def cmd_up(args: argparse.Namespace) -> int:
    scenario = _load(args)
    _positive("--deadline-s", args.deadline_s)
    _positive("--rate", args.rate)
    if args.listen is not None:
        from tools.launcher import endpoint_address

        try:
            endpoint_address(args.listen)
        except ValueError as e:
            raise UsageError(str(e)) from None
    if not args.no_auth and args.run is not None:
        from tools.acl import AclError, access_control

        try:
            access_control([], args.run)
        except AclError as e:
            raise UsageError(f"--run: {e} (or use --no-auth)") from None
    _check_outputs(args)
    if args.live is not None and args.no_record:
        raise UsageError("--live needs the recorder, which serves it (drop --no-record)")
    _check_live(args)
    if not args.no_record and not args.record:  # the default runs/<time>-<scenario>.mcap
        _writable_dir("the recordings folder", "runs")
    _warn_window(scenario)
    from tools.launcher import up

    line, relay = _status(args, "hunt up: ")
    try:
        status, log, extra = up(args, scenario, status=line if line.enabled else None)
    finally:
        line.close()
        if relay is not None:
            relay.stop()
    if log is None:
        return status or 1
    wall_s = extra.pop("wall_s")
    interrupted = extra.pop("interrupted", False)
    out = _finish(args, scenario, log, wall_s, extra)
    if interrupted:  # what ran until the signal; the recording (if any) is complete
        print(f"{PROG}: interrupted at t = {float(log.t[-1]):g} s of {scenario.run.duration_s:g} s; "
              f"the summary covers what ran" + (f"; recording {extra['recording']}" if extra.get("recording") else ""),
              file=sys.stderr, flush=True)
    return status or out


def cmd_world(args: argparse.Namespace) -> int:
    scenario = _load(args)
    _positive("--deadline-s", args.deadline_s)
    _positive("--rate", args.rate)
    _check_client_link(args)
    _apply_credentials(args)
    from world.node import main as world_main

    return world_main(args, scenario)


def cmd_agent(args: argparse.Namespace) -> int:
    if args.id is not None and args.id < 0:
        raise UsageError(f"--id must be >= 0, got {args.id}")
    _positive("--world-grace-s", args.world_grace_s)
    _check_client_link(args)
    _apply_credentials(args)
    _id_from_user(args)
    from agent.node import main as agent_main

    return agent_main(args)


def cmd_record(args: argparse.Namespace) -> int:
    if args.scenario is None:
        given = [flag for flag, v in (("--set", args.sets), ("--robots", args.robots),
                                      ("--duration", args.duration), ("--seed", args.seed)) if v]
        if given:
            raise UsageError(f"{given[0]} needs a SCENARIO")
        scenario = None
    else:
        scenario = _load(args)
    if not (args.grace_s >= 0 and math.isfinite(args.grace_s)):
        raise UsageError(f"--grace-s must be >= 0, got {args.grace_s}")
    _positive("--flush-interval-s", args.flush_interval_s)
    _check_live(args)
    _check_client_link(args)
    _apply_credentials(args)
    from tools.recorder import main as record_main

    return record_main(args, scenario)


def _recording_error(e) -> int:
    print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
    return 2


def cmd_report(args: argparse.Namespace) -> int:
    from tools.mcap_io import RecordingError
    from tools.report import load_run, warn_partial

    try:
        data = load_run(args.file)
    except RecordingError as e:
        return _recording_error(e)
    warn_partial(data, args.file, PROG)
    return _finish(args, data.scenario, data.log, data.wall_s, data.extra)


def cmd_plot(args: argparse.Namespace) -> int:
    from tools.mcap_io import RecordingError
    from tools.report import plot

    try:
        status, _ = _status(args, "hunt plot: ")
        try:
            paths = plot(args.file, args.out, args.animate, status=status)
        finally:
            status.close()
    except RecordingError as e:
        return _recording_error(e)
    except OSError as e:
        print(f"{PROG}: error: cannot write figures to {args.out}: {e.strerror}", file=sys.stderr)
        return 1
    wrote_files(f"{PROG} plot", args.out, paths)
    return 0


def cmd_mcap_recover(args: argparse.Namespace) -> int:
    from tools.mcap_io import RecordingError, recover_files

    try:
        r = recover_files(args.input, args.output)
    except RecordingError as e:
        return _recording_error(e)
    except OSError as e:
        print(f"{PROG}: error: cannot write {args.output}: {e.strerror}", file=sys.stderr)
        return 1
    if r.complete:
        what = "it was complete"
    else:
        what = (f"kept {r.good_bytes} of {r.size} bytes; the rest was lost"
                + (f" ({r.why})" if r.why else ""))
    print(f"{PROG} mcap recover: wrote {args.output}: {r.messages} messages from {r.chunks} chunks, "
          f"{r.metadata} metadata records; {what}", file=sys.stderr)
    return 0


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: another host, as far as we can tell


def cmd_router(args: argparse.Namespace) -> int:
    from tools.launcher import endpoint_address

    args.listen = args.listen or ["tcp/127.0.0.1:7447"]
    tls_files = (args.tls_ca, args.tls_cert, args.tls_key)
    if any(tls_files) and not all(tls_files):
        raise UsageError("--tls-ca, --tls-cert and --tls-key go together")
    for ep in [*args.listen, *args.connect]:
        try:
            endpoint_address(ep, ("tcp", "tls"))
        except ValueError as e:
            raise UsageError(str(e)) from None
        if ep.startswith("tls/") and not args.tls_cert:
            raise UsageError(f"{ep}: a tls/ endpoint needs --tls-ca, --tls-cert and --tls-key "
                             "(hunt credentials DIR --router NAME=HOST makes them)")
    for f in (f for f in tls_files if f):
        if not os.path.isfile(f):
            raise UsageError(f"cannot read the TLS file {f}")
    for ep in args.connect:
        host, _ = endpoint_address(ep, ("tcp", "tls"))
        if ep.startswith("tcp/") and not _is_loopback(host) and not args.insecure:
            raise UsageError(f"--connect {ep}: a plain tcp/ link to another host carries every message, "
                             "truth included, in clear; use tls/HOST:PORT (hunt credentials --router) or pass --insecure")
        if ep.startswith("tcp/") and args.dictionary is not None:
            raise UsageError(f"--connect {ep} with --dictionary: a router cannot tell who answers a tcp/ "
                             "link (usrpwd authenticates the connecting side only), so its ACL would deny "
                             "everything from it; link routers with tls/ endpoints")
    if args.exit_after_run and (not args.run or any(c in args.run for c in "*$/?#")):
        raise UsageError(f"--exit-after-run needs the --run NAME it watches, got {args.run!r}")
    if args.no_limits and (args.max_robots is not None or args.max_rate is not None):
        raise UsageError("--no-limits cannot be combined with --max-robots or --max-rate")
    if args.max_robots is not None and not 1 <= args.max_robots <= MAX_ITEMS_ROBOTS:
        raise UsageError(f"--max-robots must be within 1..{MAX_ITEMS_ROBOTS}, got {args.max_robots}")
    if args.max_rate is not None:
        _positive("--max-rate", args.max_rate)
    args.router_credentials = None
    if args.dictionary is not None:
        from tools.acl import ROUTER_ROLE, AclError
        from tools.router import auth_settings

        try:
            auth_settings(args.dictionary, args.run)
        except AclError as e:
            raise UsageError(str(e)) from None
        if args.connect:
            from agent.transport import CredentialsError, credentials_from_env

            _apply_credentials(args)
            try:
                creds = credentials_from_env()
            except CredentialsError as e:
                raise UsageError(str(e)) from None
            if creds is None or creds.user != ROUTER_ROLE:
                raise UsageError("--connect with --dictionary: the other routers refuse a router without "
                                 f"credentials; pass --user {ROUTER_ROLE} --password-file DIR/{ROUTER_ROLE}"
                                 + (f" (got user {creds.user!r})" if creds is not None else ""))
            args.router_credentials = creds
    elif args.user is not None or args.password_file is not None:
        raise UsageError("--user and --password-file are for --connect with --dictionary (a mesh with "
                         "access control)")
    from tools.router import main as router_main

    return router_main(args)


def cmd_credentials(args: argparse.Namespace) -> int:
    from tools.acl import AclError, credential_users, write_credentials_dir

    if not 0 <= args.robots <= 10_000:
        raise UsageError(f"--robots must be in 0..10000, got {args.robots}")
    routers = {}
    try:
        if args.router:
            from tools.tls import parse_router_spec

            for spec in args.router:
                name, hosts = parse_router_spec(spec)
                if name in routers:
                    raise AclError(f"--router {name} appears twice")
                routers[name] = hosts
        mode = 0o644 if args.for_compose else 0o600
        paths = write_credentials_dir(args.dir, credential_users(args.robots), mode)
        if routers:
            from tools.tls import make_router_certificates

            paths.update({f"tls/{k}": v for k, v in make_router_certificates(args.dir, routers, mode).items()})
    except AclError as e:
        raise UsageError(str(e)) from None
    n_tls = f" and {len(routers)} router certificate(s) in {args.dir}/tls" if routers else ""
    print(f"{PROG} credentials: wrote {paths['users']} and {len(credential_users(args.robots))} password "
          f"files{n_tls}", file=sys.stderr)
    return 0


def whole_lines(stream) -> None:
    """Make each print() to `stream` one write(2) of the whole line. Unbuffered (PYTHONUNBUFFERED,
    `python -u`), print writes its text and its newline as two writes, and the children of `hunt
    up`, which share one pipe to the launcher's stderr, can then splice each other's lines (at a
    run's end the world and every agent log "done" at once). Line-buffered, a line up to the
    buffer's size leaves in one write, whole (a pipe keeps writes of up to 4096 bytes whole)."""
    try:
        stream.reconfigure(line_buffering=True, write_through=False)
    except (AttributeError, ValueError, OSError):  # not a TextIOWrapper (a test's capture), closed
        pass


def main(argv: Sequence[str] | None = None) -> int:
    whole_lines(sys.stdout)
    whole_lines(sys.stderr)
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return args.func(args)
    except (UsageError, ScenarioError) as e:
        print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --help / --version: argparse exits 0 after printing
        return e.code if isinstance(e.code, int) else 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
