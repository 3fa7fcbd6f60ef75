"""``PolicyClient``: one API over gRPC (``grpc://host:port``) and HTTP (``http://host:port``).

    client = PolicyClient("grpc://localhost:50051", timeout=1.0)
    info = client.info()
    result = client.act(obs)                       # obs: {key: np.ndarray} as info().observation says
    result = client.act(obs, mode="fixed", steps=5, max_nfe=4, seed=0)

Every call has a timeout; UNAVAILABLE (server not up yet, draining, connection refused) is retried
with exponential backoff a bounded number of times; every other failure raises at once as one of
the exceptions in ``d3p_client.types``. Observations are checked against ``info()`` before sending.
"""

from __future__ import annotations

import asyncio
import queue
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlparse

import grpc
import httpx
import numpy as np

from d3p.v1 import codec
from d3p.v1 import policy_pb2 as pb
from d3p.v1 import policy_pb2_grpc as pb_grpc

from .types import (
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

PROTOBUF = "application/x-protobuf"
_MODES, _MODE_NAMES, _DTYPES = codec.MODES, codec.MODE_NAMES, codec.DTYPE_NAMES  # one table, in the wire package


@dataclass(frozen=True)
class RetryPolicy:
    attempts: int = 4  # total tries on UNAVAILABLE, including the first
    backoff_s: float = 0.05  # first wait; doubles each retry
    max_backoff_s: float = 1.0


# --- message helpers shared by every transport -------------------------------------------------
def info_from_pb(m: pb.PolicyInfo) -> PolicyInfo:
    def spec(s: pb.TensorSpec) -> TensorSpec:
        return TensorSpec(s.name, tuple(int(d) for d in s.shape), _DTYPES.get(s.dtype, "float32"))

    return PolicyInfo(
        name=m.name,
        task=m.task,
        observation=tuple(spec(s) for s in m.observation),
        action=spec(m.action),
        act_steps=m.act_steps,
        num_levels=m.num_levels,
        has_adaptor=m.has_adaptor,
        adaptor_trained=m.adaptor_trained,
        default_mode=_MODE_NAMES.get(m.default_mode, ""),
        checkpoint_digest=m.checkpoint_digest,
        description=m.description,
        is_default=m.is_default,
    )


def info_from_json(d: dict) -> PolicyInfo:
    def spec(s: dict) -> TensorSpec:
        return TensorSpec(s["name"], tuple(s["shape"]), s["dtype"])

    return PolicyInfo(
        name=d["name"],
        task=d["task"],
        observation=tuple(spec(s) for s in d["observation"]),
        action=spec(d["action"]),
        act_steps=d["act_steps"],
        num_levels=d["num_levels"],
        has_adaptor=d["has_adaptor"],
        adaptor_trained=d["adaptor_trained"],
        default_mode=d["default_mode"],
        checkpoint_digest=d["checkpoint_digest"],
        description=d.get("description", ""),
        is_default=d.get("is_default", False),
    )


def check_observation(info: PolicyInfo, obs: dict[str, Any]) -> dict[str, np.ndarray]:
    """Arrays of the right keys, shapes and finite values, or InvalidInput naming the field."""
    want = {s.name: s for s in info.observation}
    extra = sorted(set(obs) - set(want))
    if extra:
        raise InvalidInput(f"observation[{extra[0]!r}]: unknown key; policy {info.name} takes {list(want)}", f"observation[{extra[0]!r}]")
    out = {}
    for name, s in want.items():
        f = f"observation[{name!r}]"
        if name not in obs:
            raise InvalidInput(f"{f}: missing", f)
        a = np.asarray(obs[name], dtype=np.float32)
        if a.shape != s.shape:
            raise InvalidInput(f"{f}: shape must be {list(s.shape)}, got {list(a.shape)}", f)
        if not np.all(np.isfinite(a)):
            raise InvalidInput(f"{f}: contains NaN or Inf", f)
        out[name] = a
    return out


def build_request(
    obs: dict[str, np.ndarray], policy: str, mode: str, steps: int, max_nfe: int, min_nfe: int, seed: int | None, request_id: str
) -> pb.ActRequest:
    if mode not in _MODES:
        raise InvalidInput(f"options.mode: must be 'd3p', 'fixed' or '', got {mode!r}", "options.mode")
    opts = pb.ActOptions(policy=policy, mode=_MODES[mode], steps=steps, max_nfe=max_nfe, min_nfe=min_nfe, request_id=request_id)
    if seed is not None:
        opts.seed = seed
    return pb.ActRequest(observation=[codec.encode(k, v) for k, v in obs.items()], options=opts)


def http_act_payload(req: pb.ActRequest, timeout_s: float) -> tuple[bytes, dict[str, str]]:
    """The protobuf body and headers of POST /v1/act (the server drops the row past the timeout)."""
    return req.SerializeToString(), {"content-type": PROTOBUF, "accept": PROTOBUF, "x-d3p-timeout-ms": str(timeout_s * 1000)}


def parse_act_response(content: bytes) -> pb.ActResponse:
    m = pb.ActResponse()
    m.ParseFromString(content)
    return m


def result_from_pb(m: pb.ActResponse, latency_ms: float, attempts: int) -> ActResult:
    return ActResult(
        actions=np.array(codec.decode(m.actions, "actions"), dtype=np.float32),
        nfe=m.nfe,
        levels=tuple(m.levels),
        timing=Timing(m.timing.queue_ms, m.timing.compute_ms, m.timing.total_ms),
        latency_ms=latency_ms,
        policy=m.policy,
        mode=_MODE_NAMES.get(m.mode, ""),
        act_steps=m.act_steps,
        checkpoint_digest=m.checkpoint_digest,
        request_id=m.request_id,
        attempts=attempts,
        nfe_cap=m.nfe_cap,
    )


def _grpc_error(e: grpc.RpcError) -> ClientError:
    code, details = e.code(), e.details() or ""
    if code == grpc.StatusCode.INVALID_ARGUMENT:
        return InvalidInput(details, details.split(":", 1)[0] if ":" in details else None)
    if code == grpc.StatusCode.NOT_FOUND:
        return PolicyNotFound(details)
    if code == grpc.StatusCode.RESOURCE_EXHAUSTED:
        retry = None
        for k, v in e.trailing_metadata() or ():
            if k == "retry-after-ms":
                retry = float(v) / 1000
        return Overloaded(details, retry)
    if code == grpc.StatusCode.DEADLINE_EXCEEDED:
        return DeadlineExceeded(details or "deadline exceeded")
    if code == grpc.StatusCode.UNAVAILABLE:
        return Unavailable(details or "server unavailable")
    if code == grpc.StatusCode.UNAUTHENTICATED:
        return Unauthenticated(details)
    return ServerError(f"{code.name}: {details}")


def _http_error(r: httpx.Response) -> ClientError:
    try:
        err = r.json()["error"]
        message, field = err.get("message", r.text), err.get("field")
    except Exception:
        message, field = r.text, None
    if r.status_code == 422:
        return InvalidInput(message, field)
    if r.status_code == 404:
        return PolicyNotFound(message)
    if r.status_code == 429:
        ra = r.headers.get("retry-after")
        return Overloaded(message, float(ra) if ra else None)
    if r.status_code == 504:
        return DeadlineExceeded(message)
    if r.status_code == 503:
        return Unavailable(message)
    if r.status_code == 401:
        return Unauthenticated(message)
    return ServerError(f"HTTP {r.status_code}: {message}")


def _parse_url(url: str) -> tuple[str, str, bool]:
    """'grpc://h:p' | 'grpcs://h:p' | 'http://h:p' | 'https://h:p' → (kind, target, tls)."""
    u = urlparse(url)
    if u.scheme in ("grpc", "grpcs"):
        if not u.hostname or not u.port:
            raise ValueError(f"gRPC URL needs host and port: {url!r}")
        return "grpc", f"{u.hostname}:{u.port}", u.scheme == "grpcs"
    if u.scheme in ("http", "https"):
        return "http", url.rstrip("/"), u.scheme == "https"
    raise ValueError(f"URL must start with grpc://, grpcs://, http:// or https://, got {url!r}")


# --- the synchronous client --------------------------------------------------------------------
class PolicyClient:
    """Blocking client for control loops. Thread-safe for ``act``; one ``stream()`` per thread."""

    def __init__(
        self,
        url: str,
        timeout: float = 2.0,
        token: str | None = None,
        tls: bool | None = None,
        root_certificates: bytes | str | None = None,
        retry: RetryPolicy | None = None,
        check_inputs: bool = True,
    ):
        self.kind, self.target, scheme_tls = _parse_url(url)
        self.tls = scheme_tls if tls is None else tls
        self.timeout = timeout
        self.token = token
        self.retry = retry or RetryPolicy()
        self.check_inputs = check_inputs
        self._info: dict[str, PolicyInfo] = {}
        roots = root_certificates.encode() if isinstance(root_certificates, str) else root_certificates
        if self.kind == "grpc":
            if self.tls:
                self._channel = grpc.secure_channel(self.target, grpc.ssl_channel_credentials(root_certificates=roots))
            else:
                self._channel = grpc.insecure_channel(self.target)
            self._stub = pb_grpc.PolicyServiceStub(self._channel)
            self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        else:
            base = self.target
            if self.tls and base.startswith("http://"):
                base = "https://" + base[len("http://") :]
            verify: Any = True
            if roots is not None:
                import ssl

                verify = ssl.create_default_context(cadata=roots.decode())
            headers = {"authorization": f"Bearer {token}"} if token else {}
            self._http = httpx.Client(base_url=base, timeout=timeout, verify=verify, headers=headers)

    def close(self) -> None:
        if self.kind == "grpc":
            self._channel.close()
        else:
            self._http.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- retries ----------------------------------------------------------------------------------
    def _with_retries(self, fn):
        delay = self.retry.backoff_s
        for attempt in range(1, self.retry.attempts + 1):
            try:
                return fn(), attempt
            except Unavailable:
                if attempt == self.retry.attempts:
                    raise
                time.sleep(delay)
                delay = min(delay * 2, self.retry.max_backoff_s)
        raise AssertionError("unreachable")

    # --- calls ------------------------------------------------------------------------------------
    def info(self, policy: str = "", refresh: bool = False) -> PolicyInfo:
        """The policy's observation spec and facts (cached)."""
        if policy in self._info and not refresh:
            return self._info[policy]
        if self.kind == "grpc":

            def call():
                try:
                    return info_from_pb(
                        self._stub.GetPolicyInfo(pb.GetPolicyInfoRequest(policy=policy), timeout=self.timeout, metadata=self._metadata)
                    )
                except grpc.RpcError as e:
                    raise _grpc_error(e) from None

        else:

            def call():
                path = f"/v1/policies/{policy}" if policy else "/v1/policies"
                r = self._http_call("GET", path)
                if policy:
                    return info_from_json(r.json())
                return next(info_from_json(p) for p in r.json()["policies"] if p["is_default"])

        info, _ = self._with_retries(call)
        self._info[policy] = info
        self._info.setdefault(info.name, info)
        return info

    def list_policies(self) -> list[PolicyInfo]:
        if self.kind == "grpc":
            try:
                resp = self._stub.ListPolicies(pb.ListPoliciesRequest(), timeout=self.timeout, metadata=self._metadata)
            except grpc.RpcError as e:
                raise _grpc_error(e) from None
            return [info_from_pb(p) for p in resp.policies]
        return [info_from_json(p) for p in self._http_call("GET", "/v1/policies").json()["policies"]]

    def _http_call(self, method: str, path: str, **kw) -> httpx.Response:
        try:
            r = self._http.request(method, path, **kw)
        except httpx.TimeoutException as e:
            raise DeadlineExceeded(f"no answer within the timeout: {e}") from None
        except httpx.TransportError as e:
            raise Unavailable(f"cannot reach {self.target}: {e}") from None
        if r.status_code != 200:
            raise _http_error(r)
        return r

    def _prepare(self, obs, policy, mode, steps, max_nfe, min_nfe, seed, request_id) -> pb.ActRequest:
        if self.check_inputs:
            obs = check_observation(self.info(policy), obs)
        else:
            obs = {k: np.asarray(v, dtype=np.float32) for k, v in obs.items()}
        return build_request(obs, policy, mode, steps, max_nfe, min_nfe, seed, request_id or uuid.uuid4().hex[:16])

    def act(
        self,
        obs: dict[str, Any],
        *,
        policy: str = "",
        mode: str = "",
        steps: int = 0,
        max_nfe: int = 0,
        min_nfe: int = 0,
        seed: int | None = None,
        request_id: str = "",
        timeout: float | None = None,
    ) -> ActResult:
        """One action chunk for one observation."""
        req = self._prepare(obs, policy, mode, steps, max_nfe, min_nfe, seed, request_id)
        t = self.timeout if timeout is None else timeout
        if self.kind == "grpc":

            def call():
                try:
                    return self._stub.Act(req, timeout=t, metadata=self._metadata)
                except grpc.RpcError as e:
                    raise _grpc_error(e) from None

        else:
            body, headers = http_act_payload(req, t)

            def call():
                return parse_act_response(self._http_call("POST", "/v1/act", content=body, headers=headers, timeout=t).content)

        t0 = time.perf_counter()
        msg, attempts = self._with_retries(call)
        return result_from_pb(msg, (time.perf_counter() - t0) * 1e3, attempts)

    def stream(self, timeout: float | None = None) -> StreamSession:
        """A long-lived session for one control loop: one gRPC stream (HTTP: one kept-alive connection)."""
        return StreamSession(self, self.timeout if timeout is None else timeout)


class StreamSession:
    """``act`` calls in order over one gRPC bidirectional stream; same API as ``PolicyClient.act``."""

    def __init__(self, client: PolicyClient, timeout: float):
        self.client = client
        self.timeout = timeout
        self._closed = False
        if client.kind == "grpc":
            self._requests: queue.Queue = queue.Queue()
            self._responses = client._stub.StreamAct(iter(self._requests.get, None), metadata=client._metadata)
            self._answers: queue.Queue = queue.Queue()
            self._reader = threading.Thread(target=self._read, daemon=True)
            self._reader.start()

    def _read(self) -> None:
        try:
            for m in self._responses:
                self._answers.put(m)
            self._answers.put(Unavailable("stream closed by the server"))
        except grpc.RpcError as e:
            self._answers.put(_grpc_error(e))

    def act(
        self,
        obs: dict[str, Any],
        *,
        policy: str = "",
        mode: str = "",
        steps: int = 0,
        max_nfe: int = 0,
        min_nfe: int = 0,
        seed: int | None = None,
        request_id: str = "",
        timeout: float | None = None,
    ) -> ActResult:
        """The same options as ``PolicyClient.act`` (a misspelt one is a TypeError, not ignored)."""
        if self._closed:
            raise ClientError("stream session is closed")
        timeout = self.timeout if timeout is None else timeout
        if self.client.kind != "grpc":
            return self.client.act(
                obs,
                policy=policy,
                mode=mode,
                steps=steps,
                max_nfe=max_nfe,
                min_nfe=min_nfe,
                seed=seed,
                request_id=request_id,
                timeout=timeout,
            )
        req = self.client._prepare(obs, policy, mode, steps, max_nfe, min_nfe, seed, request_id)
        t0 = time.perf_counter()
        self._requests.put(req)
        try:
            m = self._answers.get(timeout=timeout)
        except queue.Empty:
            self.close()
            raise DeadlineExceeded(f"no answer on the stream within {timeout} s; session closed") from None
        if isinstance(m, ClientError):
            self._closed = True
            raise m
        return result_from_pb(m, (time.perf_counter() - t0) * 1e3, 1)

    def close(self) -> None:
        if not self._closed and self.client.kind == "grpc":
            self._requests.put(None)
            self._responses.cancel()
        self._closed = True

    def __enter__(self) -> StreamSession:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- asyncio -----------------------------------------------------------------------------------
class AsyncPolicyClient:
    """The asyncio twin of ``PolicyClient`` (grpc.aio / httpx.AsyncClient); same options and errors."""

    def __init__(
        self,
        url: str,
        timeout: float = 2.0,
        token: str | None = None,
        tls: bool | None = None,
        root_certificates: bytes | None = None,
        retry: RetryPolicy | None = None,
        check_inputs: bool = True,
    ):
        self.kind, self.target, scheme_tls = _parse_url(url)
        self.tls = scheme_tls if tls is None else tls
        self.timeout = timeout
        self.retry = retry or RetryPolicy()
        self.check_inputs = check_inputs
        self._info: dict[str, PolicyInfo] = {}
        if self.kind == "grpc":
            creds = grpc.ssl_channel_credentials(root_certificates=root_certificates) if self.tls else None
            self._channel = grpc.aio.secure_channel(self.target, creds) if creds else grpc.aio.insecure_channel(self.target)
            self._stub = pb_grpc.PolicyServiceStub(self._channel)
            self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        else:
            verify: Any = True
            if root_certificates is not None:
                import ssl

                verify = ssl.create_default_context(cadata=root_certificates.decode())
            headers = {"authorization": f"Bearer {token}"} if token else {}
            self._http = httpx.AsyncClient(base_url=self.target, timeout=timeout, verify=verify, headers=headers)

    async def close(self) -> None:
        if self.kind == "grpc":
            await self._channel.close()
        else:
            await self._http.aclose()

    async def __aenter__(self) -> AsyncPolicyClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def _with_retries(self, fn):
        delay = self.retry.backoff_s
        for attempt in range(1, self.retry.attempts + 1):
            try:
                return await fn(), attempt
            except Unavailable:
                if attempt == self.retry.attempts:
                    raise
                await asyncio.sleep(delay)
                delay = min(delay * 2, self.retry.max_backoff_s)
        raise AssertionError("unreachable")

    async def _http_call(self, method: str, path: str, **kw) -> httpx.Response:
        try:
            r = await self._http.request(method, path, **kw)
        except httpx.TimeoutException as e:
            raise DeadlineExceeded(f"no answer within the timeout: {e}") from None
        except httpx.TransportError as e:
            raise Unavailable(f"cannot reach {self.target}: {e}") from None
        if r.status_code != 200:
            raise _http_error(r)
        return r

    async def info(self, policy: str = "", refresh: bool = False) -> PolicyInfo:
        if policy in self._info and not refresh:
            return self._info[policy]
        if self.kind == "grpc":

            async def call():
                try:
                    m = await self._stub.GetPolicyInfo(
                        pb.GetPolicyInfoRequest(policy=policy), timeout=self.timeout, metadata=self._metadata
                    )
                except grpc.RpcError as e:
                    raise _grpc_error(e) from None
                return info_from_pb(m)

        else:

            async def call():
                if policy:
                    return info_from_json((await self._http_call("GET", f"/v1/policies/{policy}")).json())
                r = await self._http_call("GET", "/v1/policies")
                return next(info_from_json(p) for p in r.json()["policies"] if p["is_default"])

        info, _ = await self._with_retries(call)
        self._info[policy] = info
        return info

    async def act(
        self,
        obs: dict[str, Any],
        *,
        policy: str = "",
        mode: str = "",
        steps: int = 0,
        max_nfe: int = 0,
        min_nfe: int = 0,
        seed: int | None = None,
        request_id: str = "",
        timeout: float | None = None,
    ) -> ActResult:
        if self.check_inputs:
            obs = check_observation(await self.info(policy), obs)
        req = build_request(obs, policy, mode, steps, max_nfe, min_nfe, seed, request_id or uuid.uuid4().hex[:16])
        t = self.timeout if timeout is None else timeout
        if self.kind == "grpc":

            async def call():
                try:
                    return await self._stub.Act(req, timeout=t, metadata=self._metadata)
                except grpc.RpcError as e:
                    raise _grpc_error(e) from None

        else:
            body, headers = http_act_payload(req, t)

            async def call():
                return parse_act_response((await self._http_call("POST", "/v1/act", content=body, headers=headers, timeout=t)).content)

        t0 = time.perf_counter()
        msg, attempts = await self._with_retries(call)
        return result_from_pb(msg, (time.perf_counter() - t0) * 1e3, attempts)


def iter_chunks(result: ActResult) -> Iterator[np.ndarray]:
    """The rows of a chunk that are meant to be executed (the first act_steps)."""
    yield from result.actions[: result.act_steps]
