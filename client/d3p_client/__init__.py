"""Client SDK for the D3P policy server. No torch: a robot's control computer installs only this.

from d3p_client import PolicyClient
client = PolicyClient("grpc://localhost:50051")
result = client.act(obs)          # result.actions (Tp, Da), result.nfe, result.timing
"""

from .client import AsyncPolicyClient, AsyncStreamSession, PolicyClient, RetryPolicy, StreamSession
from .types import (
    ActOptions,
    ActResult,
    ClientError,
    DeadlineExceeded,
    InvalidInput,
    Overloaded,
    PolicyInfo,
    PolicyNotFound,
    ServerError,
    TensorSpec,
    Timing,
    Unauthenticated,
    Unavailable,
)

__version__ = "0.1.0"
__all__ = [
    "ActOptions",
    "AsyncStreamSession",
    "ActResult",
    "AsyncPolicyClient",
    "ClientError",
    "DeadlineExceeded",
    "InvalidInput",
    "Overloaded",
    "PolicyClient",
    "PolicyInfo",
    "PolicyNotFound",
    "RetryPolicy",
    "ServerError",
    "StreamSession",
    "TensorSpec",
    "Timing",
    "Unauthenticated",
    "Unavailable",
]
