"""A `hunt agent` that is warm before it starts, for tests that add a robot to a running
lockstep world: `python -m tests.warm_agent AGENT-ARGS...`.

It imports everything an agent needs and loads (or compiles) the estimator kernels, prints
READY on stdout, waits for SIGUSR1, then runs `hunt agent AGENT-ARGS...` in this process. That
is how `hunt up` adds a robot (a fork of its warm agent server, tools/agent_server.py); a cold
interpreter spends 1-3 s (more on a loaded machine) importing, during which a lockstep world
runs tens of simulated seconds on, past the end of a short run.
"""

import signal
import sys

READY = "warm agent: ready"


def main() -> int:
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGUSR1})  # before READY: no signal is lost
    import agent.node  # noqa: F401
    import tools.cli
    from agent import kernels

    kernels.prepare()
    print(READY, flush=True)
    signal.sigwait({signal.SIGUSR1})
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGUSR1})
    return tools.cli.main(["agent", *sys.argv[1:]])


if __name__ == "__main__":
    sys.exit(main())
