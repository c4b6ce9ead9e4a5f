"""Imported once by `hunt up`'s agent server (tools/agent_server.py) before it forks agents:
everything an agent imports, and the estimator kernels compiled or loaded from numba's cache,
so no agent pays for them. Says so when it had to compile (a fresh cache)."""

import gc
import sys

from tools.agent_server import name_process

name_process(b"hunt-agent-srv")  # first: `ps` shows what this process is while it imports

import agent.node  # noqa: E402,F401  (zenoh is imported; no session is opened before a fork)
import tools.cli  # noqa: E402,F401
from agent import kernels  # noqa: E402

if kernels.available():
    _took, _compiled = kernels.prepare()
    if _compiled:
        print(f"hunt up: compiled the estimator kernels once for all agents in {_took:.1f} s "
              "(cached for later runs)", file=sys.stderr, flush=True)
else:
    print(f"hunt up: estimator kernels off ({kernels.why_not()}); the agents run the numpy path",
          file=sys.stderr, flush=True)

# the agents are forks of this process: keep the collector off the objects they inherit
# (a collection in each agent would touch, and so copy, every page of numba's heap)
gc.collect()
gc.freeze()
