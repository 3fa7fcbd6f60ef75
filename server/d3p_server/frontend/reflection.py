"""gRPC server reflection for every service the server answers, KServe's included.

The KServe messages are compiled under ``d3p.kserve.v2`` (so they never collide with a client's
copy of the ``inference`` package in one Python process) but served as
``inference.GRPCInferenceService``. Reflection must describe what is on the wire, so it answers
from its own descriptor pool: the project's, health's and reflection's files as compiled, plus the
KServe file with its package renamed to ``inference``. A reflecting client (grpcurl, Postman,
``ProtoReflectionDescriptorDatabase``) then sees the protocol's own names, and the default pool,
which tritonclient shares when it runs in the same process, is left alone.
"""

from __future__ import annotations

from collections.abc import Iterable

import grpc
from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pool import DescriptorPool
from grpc_reflection.v1alpha import reflection, reflection_pb2

from d3p.kserve.v2 import inference_pb2 as kpb

KSERVE_PACKAGE = "inference"  # the Open Inference Protocol's package on the wire


def _renamed(proto: descriptor_pb2.FileDescriptorProto, old: str, new: str) -> descriptor_pb2.FileDescriptorProto:
    """``proto`` with its package ``old`` called ``new``, every type reference included."""
    out = descriptor_pb2.FileDescriptorProto()
    out.CopyFrom(proto)
    out.package = new
    prefix, replacement = f".{old}.", f".{new}."

    def fix(name: str) -> str:
        return replacement + name[len(prefix) :] if name.startswith(prefix) else name

    def walk(messages: Iterable[descriptor_pb2.DescriptorProto]) -> None:
        for m in messages:
            for f in m.field:
                if f.type_name:
                    f.type_name = fix(f.type_name)
            walk(m.nested_type)

    walk(out.message_type)
    for service in out.service:
        for method in service.method:
            method.input_type = fix(method.input_type)
            method.output_type = fix(method.output_type)
    return out


def descriptor_pool(files: Iterable[FileDescriptor]) -> DescriptorPool:
    """A pool holding ``files`` (with their imports) and the KServe file under ``inference``."""
    pool = DescriptorPool()
    added: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        if fd.name in added:
            return
        for dep in fd.dependencies:
            add(dep)
        proto = descriptor_pb2.FileDescriptorProto()
        fd.CopyToProto(proto)
        pool.Add(proto)
        added.add(fd.name)

    for fd in files:
        add(fd)
    for dep in kpb.DESCRIPTOR.dependencies:
        add(dep)
    proto = descriptor_pb2.FileDescriptorProto()
    kpb.DESCRIPTOR.CopyToProto(proto)
    pool.Add(_renamed(proto, kpb.DESCRIPTOR.package, KSERVE_PACKAGE))
    return pool


def enable(server: grpc.aio.Server, services: dict[str, FileDescriptor], kserve_service: str) -> None:
    """Serve reflection for ``services`` (full name -> the file defining it) and the KServe service."""
    files = {**services, reflection.SERVICE_NAME: reflection_pb2.DESCRIPTOR}
    reflection.enable_server_reflection((*files, kserve_service), server, pool=descriptor_pool(files.values()))
