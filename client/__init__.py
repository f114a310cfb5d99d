"""The MBOA client library: the wire schema, policy families, the HTTP and Zenoh clients and the worker loop.

``connect(address)`` gives the HTTP client for an ``http://`` URL and the Zenoh client for an endpoint such
as ``tcp/127.0.0.1:7447``; both hand out the same :class:`Study`.
"""

from mboa.client.http import Client
from mboa.client.plot import plot_study  # matplotlib is imported only when it draws (mboa[plot])
from mboa.client.policies import Policy
from mboa.client.schema import StudySpec, Trajectory, Trial
from mboa.client.study import (
    ServiceClient,
    ServiceError,
    ServiceTimeoutError,
    ServiceUnavailableError,
    Study,
    StudyFinishedError,
    connect,
)
from mboa.client.worker import run_episode, run_worker
from mboa.client.zenoh_client import ZenohClient

__all__ = [
    "Client",
    "Policy",
    "ServiceClient",
    "ServiceError",
    "ServiceTimeoutError",
    "ServiceUnavailableError",
    "Study",
    "StudyFinishedError",
    "StudySpec",
    "Trajectory",
    "Trial",
    "ZenohClient",
    "connect",
    "plot_study",
    "run_episode",
    "run_worker",
]
