"""``PolicyClient``: one API over gRPC (``grpc://host:port``) and HTTP (``http://host:port``).

    client = PolicyClient("grpc://localhost:50051", timeout=1.0)
    info = client.info()
    result = client.act(obs)                       # obs: {key: np.ndarray} as info().observation says
    result = client.act(obs, mode="fixed", steps=5, max_nfe=4, seed=0)
    fast = ActOptions(mode="d3p", max_nfe=4); result = client.act(obs, fast, seed=1)   # options + overrides

Every call has a timeout; UNAVAILABLE (server not up yet, draining, connection refused) is retried
with exponential backoff a bounded number of times; every other failure raises at once as one of
the exceptions in ``d3p_client.types``. Observations are checked against ``info()`` before sending.
"""

from __future__ import annotations

import asyncio
import itertools
import json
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

from d3p.v1 import codec, modes
from d3p.v1 import policy_pb2 as pb
from d3p.v1 import policy_pb2_grpc as pb_grpc

from .types import (
    HTTP_STATUS,
    ActOptions,
    ActResult,
    ClientError,
    DeadlineExceeded,
    InvalidInput,
    PolicyInfo,
    TensorSpec,
    Timing,
    Unavailable,
    error_for,
)

PROTOBUF = "application/x-protobuf"
_MODES, _MODE_NAMES, _DTYPES = codec.MODES, codec.MODE_NAMES, codec.DTYPE_NAMES  # one table, in the wire package


@dataclass(frozen=True)
class RetryPolicy:
    """Tries on UNAVAILABLE (server unreachable or draining), all within the call's one timeout:
    a call returns or fails within ``timeout``, however many tries that leaves room for."""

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


_F32 = np.dtype("<f4")


class ObservationEncoder:
    """Observations → ``Tensor`` messages for one policy, from its spec (``info().observation``).

    Built once per policy, so a call does only what depends on the data: each array is taken as it
    is when it is already little-endian float32 (converted otherwise), checked for its shape and
    finite values when ``check`` is set, and its bytes wrapped in a Tensor with the spec's shape.
    """

    def __init__(self, info: PolicyInfo | None):
        self.info = info
        self.specs = [(s.name, s.shape, list(s.shape)) for s in info.observation] if info is not None else []
        self.names = {s.name for s in info.observation} if info is not None else set()

    def tensors(self, obs: dict[str, Any], check: bool) -> list[pb.Tensor]:
        """InvalidInput names the field: an unknown or missing key, a wrong shape, NaN or Inf."""
        if not check or self.info is None:  # as given, in float32: the server checks
            return [_tensor(k, _as_f32(v), None) for k, v in obs.items()]
        if len(obs) != len(self.specs) or not self.names.issuperset(obs):
            extra = sorted(set(obs) - self.names)
            if extra:
                f = f"observation[{extra[0]!r}]"
                raise InvalidInput(f"{f}: unknown key; policy {self.info.name} takes {[n for n, _, _ in self.specs]}", f)
        out = []
        for name, shape, shape_list in self.specs:
            v = obs.get(name)
            if v is None:
                f = f"observation[{name!r}]"
                raise InvalidInput(f"{f}: missing", f)
            a = _as_f32(v)
            if a.shape != shape:
                f = f"observation[{name!r}]"
                raise InvalidInput(f"{f}: shape must be {shape_list}, got {list(a.shape)}", f)
            if not np.isfinite(a).all():
                f = f"observation[{name!r}]"
                raise InvalidInput(f"{f}: contains NaN or Inf", f)
            out.append(_tensor(name, a, shape_list))
        return out


def _as_f32(v: Any) -> np.ndarray:
    return v if type(v) is np.ndarray and v.dtype == _F32 else np.asarray(v, dtype=_F32)


def _tensor(name: str, a: np.ndarray, shape: list[int] | None) -> pb.Tensor:
    return pb.Tensor(name=name, shape=shape if shape is not None else a.shape, dtype=pb.DTYPE_FLOAT32, data=a.tobytes())


def _options(o: ActOptions, request_id: str) -> pb.ActOptions:
    if o.mode not in _MODES:
        raise InvalidInput(f"options.mode: must be {modes.listed()} or '', got {o.mode!r}", "options.mode")
    opts = pb.ActOptions(policy=o.policy, mode=_MODES[o.mode], steps=o.steps, max_nfe=o.max_nfe, min_nfe=o.min_nfe, request_id=request_id)
    if o.seed is not None:
        opts.seed = o.seed
    if o.falcon_epsilon or o.falcon_kappa or o.mode == "falcon":
        opts.falcon.epsilon, opts.falcon.kappa = o.falcon_epsilon, o.falcon_kappa
    return opts


def _options_of(options: ActOptions | None, overrides: dict[str, Any]) -> ActOptions:
    """``act``'s options: ``options`` (or the defaults) with the named fields replaced."""
    return (options or _DEFAULT_OPTIONS).with_(**overrides)


_DEFAULT_OPTIONS = ActOptions()


def http_act_payload(req: pb.ActRequest, timeout_s: float) -> tuple[bytes, dict[str, str]]:
    """The protobuf body and headers of POST /v1/act (the server drops the row past the timeout)."""
    return req.SerializeToString(), {"content-type": PROTOBUF, "accept": PROTOBUF, "x-d3p-timeout-ms": str(timeout_s * 1000)}


def parse_act_response(content: bytes) -> pb.ActResponse:
    m = pb.ActResponse()
    m.ParseFromString(content)
    return m


def result_from_pb(m: pb.ActResponse, latency_ms: float, attempts: int) -> ActResult:
    t = m.actions
    if t.dtype == pb.DTYPE_FLOAT32 and len(t.shape) == 2 and len(t.data) == 4 * t.shape[0] * t.shape[1]:
        actions = np.frombuffer(t.data, dtype=_F32).reshape(t.shape[0], t.shape[1]).copy()  # the common case, checked
    else:
        actions = np.array(codec.decode(t, "actions"), dtype=np.float32)  # anything else: decoded with its checks
    timing = m.timing
    return ActResult(
        actions=actions,
        nfe=m.nfe,
        levels=tuple(m.levels),
        timing=Timing(timing.queue_ms, timing.compute_ms, timing.total_ms),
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
    retry = None
    if code == grpc.StatusCode.RESOURCE_EXHAUSTED:
        for k, v in e.trailing_metadata() or ():
            if k == "retry-after-ms":
                retry = float(v) / 1000
    field = details.split(":", 1)[0] if ":" in details else None
    defaults = {grpc.StatusCode.DEADLINE_EXCEEDED: "deadline exceeded", grpc.StatusCode.UNAVAILABLE: "server unavailable"}
    return error_for(code.name.lower(), details or defaults.get(code, ""), field, retry, generic=f"{code.name}: {details}")


def _stream_error(e: pb.Error) -> ClientError:
    """A StreamAct message's error as the exception Act would have raised for it."""
    retry = e.retry_after_ms / 1000 if e.retry_after_ms else None
    return error_for(e.code, e.message, e.field or None, retry, generic=f"{e.code.upper()}: {e.message}")


def _http_error(r: httpx.Response) -> ClientError:
    try:
        err = r.json()["error"]
        message, field = err.get("message", r.text), err.get("field")
    except Exception:
        message, field = r.text, None
    ra = r.headers.get("retry-after")
    status = HTTP_STATUS.get(r.status_code, "")
    if status == "unsupported_media_type":  # this client sends only what the server takes: a server fault
        status = ""
    return error_for(status, message, field, float(ra) if ra else None, generic=f"HTTP {r.status_code}: {message}")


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


# --- what both clients share ---------------------------------------------------------------------
class _ClientCore:
    """The blocking and the asyncio client over one core: the URL and options, the policy-info cache
    and per-policy encoders, request building and the retry schedule. Subclasses do the I/O."""

    def __init__(
        self,
        url: str,
        timeout: float,
        token: str | None,
        tls: bool | None,
        root_certificates: bytes | str | None,
        retry: RetryPolicy | None,
        check_inputs: bool,
        load_balancing: str | None = None,
        keepalive_s: float | None = 30.0,
    ):
        self.kind, self.target, scheme_tls = _parse_url(url)
        if load_balancing not in (None, "pick_first", "round_robin"):
            raise ValueError(f"load_balancing must be None, 'pick_first' or 'round_robin', got {load_balancing!r}")
        if keepalive_s is not None and not keepalive_s >= 5:
            raise ValueError(f"keepalive_s must be at least 5 seconds (the server refuses faster pings) or None, got {keepalive_s!r}")
        self.load_balancing, self.keepalive_s = load_balancing, keepalive_s
        self.tls = scheme_tls if tls is None else tls
        self.timeout = timeout
        self.token = token
        self.retry = retry or RetryPolicy()
        self.check_inputs = check_inputs
        self._roots = root_certificates.encode() if isinstance(root_certificates, str) else root_certificates
        self._metadata: tuple[tuple[str, str], ...] = (("authorization", f"Bearer {token}"),) if token else ()
        self._info: dict[str, PolicyInfo] = {}
        self._encoders: dict[str, ObservationEncoder] = {}
        self._id_prefix = uuid.uuid4().hex[:8]  # request ids: unique per client, no syscall per call
        self._ids = itertools.count(1)

    def _grpc_credentials(self) -> grpc.ChannelCredentials | None:
        return grpc.ssl_channel_credentials(root_certificates=self._roots) if self.tls else None

    def _grpc_channel_args(self) -> tuple[str, list[tuple[str, Any]]]:
        """The channel's target and options. With ``load_balancing`` the host is resolved by gRPC's
        DNS resolver (``dns:///``), every address it returns gets a connection and, with
        ``round_robin``, requests rotate over them (a headless Kubernetes Service lists every pod).
        ``keepalive_s``: HTTP/2 pings on an idle connection, so a peer that vanished is noticed."""
        options: list[tuple[str, Any]] = []
        target = self.target
        if self.load_balancing is not None:
            target = f"dns:///{self.target}"
            options.append(("grpc.service_config", json.dumps({"loadBalancingConfig": [{self.load_balancing: {}}]})))
        if self.keepalive_s is not None:
            options += [
                ("grpc.keepalive_time_ms", int(self.keepalive_s * 1000)),
                ("grpc.keepalive_timeout_ms", 10_000),
                ("grpc.keepalive_permit_without_calls", 1),
                ("grpc.http2.max_pings_without_data", 0),
            ]
        return target, options

    def _http_options(self) -> dict[str, Any]:
        """``base_url``, ``verify`` and ``headers`` for an httpx client (https when ``tls``)."""
        base = self.target
        if self.tls and base.startswith("http://"):
            base = "https://" + base[len("http://") :]
        verify: Any = True
        if self._roots is not None:
            import ssl

            verify = ssl.create_default_context(cadata=self._roots.decode())
        headers = {"authorization": f"Bearer {self.token}"} if self.token else {}
        return {"base_url": base, "verify": verify, "headers": headers, "timeout": self.timeout}

    def _remember(self, policy: str, info: PolicyInfo) -> PolicyInfo:
        self._info[policy] = info
        self._info.setdefault(info.name, info)
        return info

    def _request(self, obs: dict[str, Any], info: PolicyInfo | None, o: ActOptions) -> pb.ActRequest:
        enc = self._encoders.get(o.policy)
        if enc is None or enc.info is not info:
            enc = self._encoders[o.policy] = ObservationEncoder(info)
        rid = o.request_id or f"{self._id_prefix}-{next(self._ids)}"
        return pb.ActRequest(observation=enc.tensors(obs, self.check_inputs), options=_options(o, rid))

    def _backoff_s(self, attempt: int) -> float:
        """The wait after failed try ``attempt`` (1-based): doubling from ``backoff_s``, capped."""
        return min(self.retry.backoff_s * 2 ** (attempt - 1), self.retry.max_backoff_s)


# --- the synchronous client --------------------------------------------------------------------
class PolicyClient(_ClientCore):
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
        load_balancing: str | None = None,
        keepalive_s: float | None = 30.0,
    ):
        super().__init__(url, timeout, token, tls, root_certificates, retry, check_inputs, load_balancing, keepalive_s)
        if self.kind == "grpc":
            creds = self._grpc_credentials()
            target, options = self._grpc_channel_args()
            self._channel = grpc.secure_channel(target, creds, options) if creds else grpc.insecure_channel(target, options)
            self._stub = pb_grpc.PolicyServiceStub(self._channel)
        else:
            self._http = httpx.Client(**self._http_options())

    def close(self) -> None:
        if self.kind == "grpc":
            self._channel.close()
        else:
            self._http.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _with_retries(self, fn, timeout: float):
        """``fn(remaining_s)``, tried again on Unavailable, within one deadline: ``timeout`` covers
        every try and the waits between them, so a call never takes longer than it was given."""
        deadline = time.monotonic() + timeout
        for attempt in range(1, self.retry.attempts + 1):
            try:
                return fn(deadline - time.monotonic()), attempt
            except Unavailable:
                wait = self._backoff_s(attempt)
                if attempt == self.retry.attempts or time.monotonic() + wait >= deadline:
                    raise
                time.sleep(wait)
        raise AssertionError("unreachable")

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

    # --- calls ------------------------------------------------------------------------------------
    def info(self, policy: str = "", refresh: bool = False) -> PolicyInfo:
        """The policy's observation spec and facts (cached)."""
        if policy in self._info and not refresh:
            return self._info[policy]
        if self.kind == "grpc":

            def call(remaining: float):
                try:
                    return info_from_pb(
                        self._stub.GetPolicyInfo(pb.GetPolicyInfoRequest(policy=policy), timeout=remaining, metadata=self._metadata)
                    )
                except grpc.RpcError as e:
                    raise _grpc_error(e) from None

        else:

            def call(remaining: float):
                if policy:
                    return info_from_json(self._http_call("GET", f"/v1/policies/{policy}", timeout=remaining).json())
                policies = self._http_call("GET", "/v1/policies", timeout=remaining).json()["policies"]
                return next(info_from_json(p) for p in policies if p["is_default"])

        info, _ = self._with_retries(call, self.timeout)
        return self._remember(policy, info)

    def list_policies(self) -> list[PolicyInfo]:
        if self.kind == "grpc":
            try:
                resp = self._stub.ListPolicies(pb.ListPoliciesRequest(), timeout=self.timeout, metadata=self._metadata)
            except grpc.RpcError as e:
                raise _grpc_error(e) from None
            return [info_from_pb(p) for p in resp.policies]
        return [info_from_json(p) for p in self._http_call("GET", "/v1/policies").json()["policies"]]

    def _prepare(self, obs: dict[str, Any], o: ActOptions) -> pb.ActRequest:
        info = self.info(o.policy) if self.check_inputs else None
        return self._request(obs, info, o)

    def act(self, obs: dict[str, Any], options: ActOptions | None = None, **overrides: Any) -> ActResult:
        """One action chunk for one observation. ``options`` and/or its fields by name (``ActOptions``)."""
        o = _options_of(options, overrides)
        req = self._prepare(obs, o)
        t = self.timeout if o.timeout is None else o.timeout
        if self.kind == "grpc":

            def call(remaining: float):
                try:
                    return self._stub.Act(req, timeout=remaining, metadata=self._metadata)
                except grpc.RpcError as e:
                    raise _grpc_error(e) from None

        else:

            def call(remaining: float):
                body, headers = http_act_payload(req, remaining)
                return parse_act_response(self._http_call("POST", "/v1/act", content=body, headers=headers, timeout=remaining).content)

        t0 = time.perf_counter()
        msg, attempts = self._with_retries(call, t)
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

    def act(self, obs: dict[str, Any], options: ActOptions | None = None, **overrides: Any) -> ActResult:
        """The same options as ``PolicyClient.act`` (a misspelt one is a TypeError, not ignored)."""
        if self._closed:
            raise ClientError("stream session is closed")
        o = _options_of(options, overrides)
        timeout = self.timeout if o.timeout is None else o.timeout
        if self.client.kind != "grpc":
            return self.client.act(obs, o, timeout=timeout)
        req = self.client._prepare(obs, o)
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
        if m.HasField("error"):
            raise _stream_error(m.error)  # this message failed; the stream goes on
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
class AsyncPolicyClient(_ClientCore):
    """The asyncio twin of ``PolicyClient`` (grpc.aio / httpx.AsyncClient): the same options, calls
    (``info``, ``list_policies``, ``act``, ``stream``) and errors, over the same core."""

    def __init__(
        self,
        url: str,
        timeout: float = 2.0,
        token: str | None = None,
        tls: bool | None = None,
        root_certificates: bytes | str | None = None,
        retry: RetryPolicy | None = None,
        check_inputs: bool = True,
        load_balancing: str | None = None,
        keepalive_s: float | None = 30.0,
    ):
        super().__init__(url, timeout, token, tls, root_certificates, retry, check_inputs, load_balancing, keepalive_s)
        if self.kind == "grpc":
            creds = self._grpc_credentials()
            target, options = self._grpc_channel_args()
            self._channel = grpc.aio.secure_channel(target, creds, options) if creds else grpc.aio.insecure_channel(target, options)
            self._stub = pb_grpc.PolicyServiceStub(self._channel)
        else:
            self._http = httpx.AsyncClient(**self._http_options())

    async def close(self) -> None:
        if self.kind == "grpc":
            await self._channel.close()
        else:
            await self._http.aclose()

    async def __aenter__(self) -> AsyncPolicyClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def _with_retries(self, fn, timeout: float):
        """As ``PolicyClient._with_retries``: one deadline over every try and wait."""
        deadline = time.monotonic() + timeout
        for attempt in range(1, self.retry.attempts + 1):
            try:
                return await fn(deadline - time.monotonic()), attempt
            except Unavailable:
                wait = self._backoff_s(attempt)
                if attempt == self.retry.attempts or time.monotonic() + wait >= deadline:
                    raise
                await asyncio.sleep(wait)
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

            async def call(remaining: float):
                try:
                    m = await self._stub.GetPolicyInfo(pb.GetPolicyInfoRequest(policy=policy), timeout=remaining, metadata=self._metadata)
                except grpc.RpcError as e:
                    raise _grpc_error(e) from None
                return info_from_pb(m)

        else:

            async def call(remaining: float):
                if policy:
                    return info_from_json((await self._http_call("GET", f"/v1/policies/{policy}", timeout=remaining)).json())
                r = await self._http_call("GET", "/v1/policies", timeout=remaining)
                return next(info_from_json(p) for p in r.json()["policies"] if p["is_default"])

        info, _ = await self._with_retries(call, self.timeout)
        return self._remember(policy, info)

    async def list_policies(self) -> list[PolicyInfo]:
        if self.kind == "grpc":
            try:
                resp = await self._stub.ListPolicies(pb.ListPoliciesRequest(), timeout=self.timeout, metadata=self._metadata)
            except grpc.RpcError as e:
                raise _grpc_error(e) from None
            return [info_from_pb(p) for p in resp.policies]
        return [info_from_json(p) for p in (await self._http_call("GET", "/v1/policies")).json()["policies"]]

    async def _prepare(self, obs: dict[str, Any], o: ActOptions) -> pb.ActRequest:
        info = await self.info(o.policy) if self.check_inputs else None
        return self._request(obs, info, o)

    async def act(self, obs: dict[str, Any], options: ActOptions | None = None, **overrides: Any) -> ActResult:
        """One action chunk for one observation. ``options`` and/or its fields by name (``ActOptions``)."""
        o = _options_of(options, overrides)
        req = await self._prepare(obs, o)
        t = self.timeout if o.timeout is None else o.timeout
        if self.kind == "grpc":

            async def call(remaining: float):
                try:
                    return await self._stub.Act(req, timeout=remaining, metadata=self._metadata)
                except grpc.RpcError as e:
                    raise _grpc_error(e) from None

        else:

            async def call(remaining: float):
                body, headers = http_act_payload(req, remaining)
                return parse_act_response(
                    (await self._http_call("POST", "/v1/act", content=body, headers=headers, timeout=remaining)).content
                )

        t0 = time.perf_counter()
        msg, attempts = await self._with_retries(call, t)
        return result_from_pb(msg, (time.perf_counter() - t0) * 1e3, attempts)

    def stream(self, timeout: float | None = None) -> AsyncStreamSession:
        """A long-lived session for one control loop: one gRPC stream (HTTP: one kept-alive connection)."""
        return AsyncStreamSession(self, self.timeout if timeout is None else timeout)


class AsyncStreamSession:
    """``await session.act(obs)`` in order over one gRPC bidirectional stream; ``async with`` closes it."""

    def __init__(self, client: AsyncPolicyClient, timeout: float):
        self.client = client
        self.timeout = timeout
        self._closed = False
        self._call = client._stub.StreamAct(metadata=client._metadata) if client.kind == "grpc" else None

    async def act(self, obs: dict[str, Any], options: ActOptions | None = None, **overrides: Any) -> ActResult:
        """The same options as ``AsyncPolicyClient.act``."""
        if self._closed:
            raise ClientError("stream session is closed")
        o = _options_of(options, overrides)
        timeout = self.timeout if o.timeout is None else o.timeout
        if self._call is None:
            return await self.client.act(obs, o, timeout=timeout)
        req = await self.client._prepare(obs, o)
        t0 = time.perf_counter()
        try:
            await self._call.write(req)
            m = await asyncio.wait_for(self._call.read(), timeout)
        except TimeoutError:
            await self.close()
            raise DeadlineExceeded(f"no answer on the stream within {timeout} s; session closed") from None
        except grpc.RpcError as e:
            self._closed = True
            raise _grpc_error(e) from None
        if m is grpc.aio.EOF:
            self._closed = True
            raise Unavailable("stream closed by the server")
        if m.HasField("error"):
            raise _stream_error(m.error)  # this message failed; the stream goes on
        return result_from_pb(m, (time.perf_counter() - t0) * 1e3, 1)

    async def close(self) -> None:
        if not self._closed and self._call is not None:
            self._call.cancel()
        self._closed = True

    async def __aenter__(self) -> AsyncStreamSession:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


def iter_chunks(result: ActResult) -> Iterator[np.ndarray]:
    """The rows of a chunk that are meant to be executed (the first act_steps)."""
    yield from result.actions[: result.act_steps]
