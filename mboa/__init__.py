"""MBOA: model-based Bayesian optimization for reinforcement learning (Wilson, Fern and Tadepalli, ECML 2010)
as a service that learns robot and simulator policies from very few episodes.

The distribution installs one import namespace; the repository keeps each part in a top-level folder
(``pyproject.toml`` maps them):

- ``mboa.client``: the wire schema, feature vocabulary, policy families, the HTTP client, the worker loop and
  the Gymnasium adapter. The base install (no extras) is exactly what it needs.
- ``mboa.sims``: the paper's four benchmark tasks and the rollout-worker command.
- ``mboa.service``: the optimizer (pure numerics) and the server around it; ``pip install 'mboa[server]'``.
- ``mboa.bench``: benchmarks and the demo; ``pip install 'mboa[server,bench]'``.
"""

# numpy 2 imports numpy.random on the first use of np.random; threads that get there at once (the server's
# ask threads, a worker's) can then meet a half-initialized module (a RecursionError seen in a soak's
# workers). Imported here, before any thread of ours starts.
import numpy.random  # noqa: E402, F401

__version__ = "0.2.0"
