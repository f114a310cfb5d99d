"""The MBOA client library: the wire schema, policy families, the HTTP client and the worker loop."""

from client.http import Client, ServiceError, Study, StudyFinishedError
from client.policies import Policy
from client.schema import StudySpec, Trajectory, Trial
from client.worker import run_episode, run_worker

__all__ = [
    "Client",
    "Policy",
    "ServiceError",
    "Study",
    "StudyFinishedError",
    "StudySpec",
    "Trajectory",
    "Trial",
    "run_episode",
    "run_worker",
]
