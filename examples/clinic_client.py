#!/usr/bin/env python3
"""A small handmodel client in Python: the calls a clinic's software makes, one function per step.

It creates a patient, builds a hand model from a measured hand length, asks forward and inverse
kinematics, streams a recorded data-glove trajectory through live kinematics (printing each
frame's latency), uploads an IMU calibration recording and applies it (a new model version), records
three therapy sessions and closes them, reads the patient's progress and saves the progress chart
as an SVG file. Copy it, and keep the functions you need.

Run it (from the repository root, against a server started with `handmodel serve`):

    python3 -m venv .venv
    .venv/bin/pip install -r examples/requirements.txt
    HANDMODEL_ADDR=127.0.0.1:50051 HANDMODEL_KEY_FILE=handmodel.db.key \\
        .venv/bin/python examples/clinic_client.py --chart progress.svg

Where it connects and with which API key (a flag wins over the environment):

    --addr HOST:PORT   or HANDMODEL_ADDR       default 127.0.0.1:50051
    --key-file PATH                            the file holding the API key; without the flag:
    or HANDMODEL_KEY                           the key itself (hm1.<id>.<secret>), e.g. from your
                                               secret store, else
    or HANDMODEL_KEY_FILE                      the file, default ./handmodel.db.key (the file the
                                               server's first start writes beside its database)
    --tls-ca PATH      or HANDMODEL_TLS_CA     PEM CA: talk TLS to a server run with --tls-cert
    --tls-domain NAME  or HANDMODEL_TLS_DOMAIN the name in the server's certificate (default: the
                                               host of --addr)
    --tls-client-cert PATH, --tls-client-key PATH  for a server run with --tls-client-ca

There is no flag for the key itself: a command line is visible to every user of the machine.

The Python stubs are generated from the repository's proto/ files when the script starts, into
a temporary directory that is removed at exit (nothing generated is kept). To generate them once
into your own project instead (then `from handmodel.v1 import patient_pb2, patient_pb2_grpc` with
gen/ on sys.path):

    mkdir -p gen && python -m grpc_tools.protoc -I proto --python_out=gen --grpc_python_out=gen \
        proto/handmodel/v1/*.proto

Exit status: 0 when every step answered; 1 when a call failed (its gRPC code, message and the
server's ErrorInfo reason are printed) or answered something unexpected; 2 for a usage error (no
key, a missing file, a read-only key).
"""

from __future__ import annotations

import argparse
import collections
import importlib
import math
import os
import subprocess
import sys
import tempfile
import uuid
from pathlib import Path
from types import SimpleNamespace

import grpc
from google.protobuf import json_format
from google.protobuf.timestamp_pb2 import Timestamp

HERE = Path(__file__).resolve().parent
# Every call gets a deadline: without one, a call to an unreachable server waits forever.
TIMEOUT_S = 10.0
# A session upload streams many chunks; its deadline covers the whole stream.
STREAM_TIMEOUT_S = 60.0
# Who made a model version, recorded in its provenance (your user id or application name).
CHANGED_BY = "clinic_client example"


class UsageError(Exception):
    """A problem with the command line or the local files (exit status 2)."""


# --------------------------------------------------------------------------------------------
# Setup: stubs, the API key, the channel


def generate_stubs(proto_dir: Path, out_dir: Path) -> SimpleNamespace:
    """Compiles proto/handmodel/v1/*.proto with grpc_tools.protoc and imports the modules.

    Returns one namespace holding the messages and enums of every file (pb.Patient, pb.SIDE_RIGHT,
    ...) and the service stubs (pb.PatientServiceStub, ...): they all share the package
    handmodel.v1, so one namespace reads like the .proto files."""
    files = sorted(p.relative_to(proto_dir).as_posix() for p in (proto_dir / "handmodel" / "v1").glob("*.proto"))
    if not files:
        raise UsageError(f"no .proto files under {proto_dir}/handmodel/v1 (give --proto-dir)")
    # `python -m grpc_tools.protoc` adds the well-known types (google/protobuf/*.proto) itself.
    cmd = [sys.executable, "-m", "grpc_tools.protoc", f"-I{proto_dir}",
           f"--python_out={out_dir}", f"--grpc_python_out={out_dir}", *files]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise UsageError(f"grpc_tools.protoc failed:\n{r.stdout}{r.stderr}")
    sys.path.insert(0, str(out_dir))
    pb = SimpleNamespace()
    for f in files:
        messages = importlib.import_module(f"handmodel.v1.{Path(f).stem}_pb2")
        services = importlib.import_module(f"handmodel.v1.{Path(f).stem}_pb2_grpc")
        # Messages, enums and top-level enum values (SIDE_RIGHT, ...), then the client stubs.
        names = [*messages.DESCRIPTOR.message_types_by_name, *messages.DESCRIPTOR.enum_types_by_name]
        names += [v.name for e in messages.DESCRIPTOR.enum_types_by_name.values() for v in e.values]
        pb.__dict__.update({n: getattr(messages, n) for n in names})
        pb.__dict__.update({n: getattr(services, n) for n in dir(services) if n.endswith("ServiceStub")})
    return pb


def read_api_key(key_file: Path | None) -> str:
    """The API key: from --key-file if given, else HANDMODEL_KEY, else the file HANDMODEL_KEY_FILE
    names (default ./handmodel.db.key)."""
    if key_file is None:
        key = os.environ.get("HANDMODEL_KEY", "").strip()
        if key:
            return key
        key_file = Path(os.environ.get("HANDMODEL_KEY_FILE") or "handmodel.db.key")
    try:
        key = key_file.read_text().strip()
    except OSError as e:
        raise UsageError(f"cannot read the key file {key_file}: {e.strerror} (give --key-file, "
                         "HANDMODEL_KEY or HANDMODEL_KEY_FILE)") from e
    if not key:
        raise UsageError(f"the key file {key_file} is empty")
    return key


class _CallDetails(collections.namedtuple(
        "_CallDetails", ("method", "timeout", "metadata", "credentials", "wait_for_ready", "compression")),
        grpc.ClientCallDetails):
    pass


class ApiKey(grpc.UnaryUnaryClientInterceptor, grpc.UnaryStreamClientInterceptor,
             grpc.StreamUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    """Sends `authorization: Bearer <key>` with every call, unary and streaming alike.

    An interceptor rather than call credentials because it works on a plaintext channel too (the
    server on loopback); over TLS it does the same job."""

    def __init__(self, key: str):
        self._header = ("authorization", f"Bearer {key}")

    def _add_key(self, d):
        return _CallDetails(d.method, d.timeout, list(d.metadata or ()) + [self._header], d.credentials,
                            d.wait_for_ready, d.compression)

    def intercept_unary_unary(self, continuation, details, request):
        return continuation(self._add_key(details), request)

    def intercept_unary_stream(self, continuation, details, request):
        return continuation(self._add_key(details), request)

    def intercept_stream_unary(self, continuation, details, request_iterator):
        return continuation(self._add_key(details), request_iterator)

    def intercept_stream_stream(self, continuation, details, request_iterator):
        return continuation(self._add_key(details), request_iterator)


def open_channel(args, key: str) -> grpc.Channel:
    """A channel to the server (TLS when --tls-ca is given) that sends the key with every call."""
    if args.tls_ca is None:
        channel = grpc.insecure_channel(args.addr)
    else:
        def read(path):
            try:
                return path.read_bytes() if path is not None else None
            except OSError as e:
                raise UsageError(f"cannot read {path}: {e.strerror}") from e

        creds = grpc.ssl_channel_credentials(root_certificates=read(args.tls_ca),
                                             private_key=read(args.tls_client_key),
                                             certificate_chain=read(args.tls_client_cert))
        # The name to check in the server's certificate, when it is not the host of --addr.
        options = [("grpc.ssl_target_name_override", args.tls_domain)] if args.tls_domain else []
        channel = grpc.secure_channel(args.addr, creds, options=options)
    return grpc.intercept_channel(channel, ApiKey(key))


class Api:
    """The six handmodel.v1 services on one channel."""

    def __init__(self, pb, channel):
        self.clinic = pb.ClinicServiceStub(channel)
        self.patients = pb.PatientServiceStub(channel)
        self.models = pb.ModelServiceStub(channel)
        self.kinematics = pb.KinematicsServiceStub(channel)
        self.calibration = pb.CalibrationServiceStub(channel)
        self.sessions = pb.SessionServiceStub(channel)


def new_request_id() -> str:
    # A request_id makes a create safe to retry: sent again after a lost answer, it returns what
    # the first call made instead of making a second patient. Keep it with your own record until
    # the call has answered.
    return str(uuid.uuid4())


def describe_rpc_error(e: grpc.RpcError) -> str:
    """The code, message and google.rpc.ErrorInfo of a refused call.

    ErrorInfo.reason is the stable, machine-readable part (e.g. JOINT_OUT_OF_ROM, RATE_LIMITED):
    branch on it, not on the message text. A RESOURCE_EXHAUSTED refusal with reason RATE_LIMITED
    also carries a google.rpc.RetryInfo: wait that long, then send the same request again (with
    the same request_id)."""
    from google.rpc import error_details_pb2
    from grpc_status import rpc_status

    text = f"{e.code().name}: {e.details()}"
    status = rpc_status.from_call(e)
    for detail in status.details if status is not None else ():
        if detail.Is(error_details_pb2.ErrorInfo.DESCRIPTOR):
            info = error_details_pb2.ErrorInfo()
            detail.Unpack(info)
            text += f" (reason {info.reason}" + "".join(f", {k}={v}" for k, v in sorted(info.metadata.items())) + ")"
    return text


def say(step: str, text: str):
    print(f"{step:<12} {text}", flush=True)


# --------------------------------------------------------------------------------------------
# The steps, in the order a clinic meets them


def check_key(pb, api: Api):
    """Which clinic the key belongs to and whether it may write: worth asking once at setup,
    before any patient data is sent (it reads and changes nothing on the server)."""
    me = api.clinic.GetCaller(pb.GetCallerRequest(), timeout=TIMEOUT_S)
    say("caller", f"clinic {me.clinic_id}, role {pb.KeyRole.Name(me.role)}, "
                  f"at most {me.limits.max_samples_per_chunk} samples per chunk")
    if me.role != pb.KEY_ROLE_READ_WRITE:
        raise UsageError("this key is read-only; the example creates patients and needs a read-write key")
    return me


def create_patient(pb, api: Api, reference: str):
    """A patient is the clinic's pseudonymous reference and which hand(s) are affected: the
    service stores no names."""
    patient = api.patients.CreatePatient(pb.CreatePatientRequest(
        request_id=new_request_id(),
        patient=pb.Patient(clinic_reference=reference, dominant_side=pb.SIDE_RIGHT,
                           affected_hands=pb.AFFECTED_HANDS_RIGHT),
    ), timeout=TIMEOUT_S)
    say("patient", f"{patient.name} (clinic reference {patient.clinic_reference})")
    return patient


def create_model(pb, api: Api, patient, hand_length_m: float):
    """Version 1 of the right hand, its segment lengths scaled from the hand length (wrist crease
    to the tip of the middle finger, metres) with the Buchholz 1992 coefficients."""
    version = api.models.CreateModelVersion(pb.CreateModelVersionRequest(
        parent=patient.name,
        request_id=new_request_id(),
        spec=pb.ModelSpec(side=pb.SIDE_RIGHT, hand_length_m=hand_length_m,
                          scaling_method=pb.SCALING_METHOD_BUCHHOLZ_1992),
        changed_by=CHANGED_BY,
        reason="intake measurement",
    ), timeout=TIMEOUT_S)
    # The provenance says where every segment length came from.
    index_l1 = next(s for s in version.provenance.segments if s.finger == pb.FINGER_INDEX and s.segment == 1)
    say("model", f"{version.name}: hand length {hand_length_m} m, index metacarpal "
                 f"{index_l1.length_m:.5f} m ({index_l1.source})")
    return version


def forward_kinematics(pb, api: Api, version, index_mcp_rad: float):
    """Where the fingertips are with the index MCP flexed (radians on the wire). The coordinates
    not given sit at the centre of their range; include_joint_angles lists every value used."""
    fk = api.kinematics.ForwardKinematics(pb.ForwardKinematicsRequest(
        model=pb.ModelRef(version=version.name),
        modality=pb.MODALITY_CIRCULAR,
        input=pb.PoseInput(q=pb.Coordinates(values=[
            pb.JointValue(joint=pb.JOINT_ID_INDEX_MCP_FE, value_rad=index_mcp_rad)])),
        include_joint_angles=True,
    ), timeout=TIMEOUT_S)
    tip = next(t for t in fk.tips if t.finger == pb.FINGER_INDEX).pose.position
    say("fk", f"index MCP at {math.degrees(index_mcp_rad):.1f} deg: index tip at "
              f"({tip.x:.4f}, {tip.y:.4f}, {tip.z:.4f}) m in the wrist frame")
    return fk


def inverse_kinematics(pb, api: Api, version, target):
    """The coordinates that put the index fingertip at `target` (metres, wrist frame). The answer
    never leaves the patient's range of motion: an unreachable target answers BEST_EFFORT."""
    ik = api.kinematics.InverseKinematics(pb.InverseKinematicsRequest(
        model=pb.ModelRef(version=version.name),
        modality=pb.MODALITY_CIRCULAR,
        problem=pb.IkProblem(targets=[pb.IkTarget(finger=pb.FINGER_INDEX, position=target)]),
    ), timeout=TIMEOUT_S)
    mcp = next(v.value_rad for v in ik.q if v.joint == pb.JOINT_ID_INDEX_MCP_FE)
    say("ik", f"{pb.IkStatus.Name(ik.status)}, residual {ik.position_residual_m:.1e} m after "
              f"{ik.iterations} iterations: index MCP {math.degrees(mcp):.3f} deg")
    return ik


def read_glove_trajectory(path: Path):
    """The frames of a glove recording: (t_s, 24 joint angles in JointId order) per CSV row."""
    frames = []
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line or line.startswith("#") or line.startswith("t_s"):
            continue
        values = [float(x) for x in line.split(",")]
        frames.append((values[0], values[1:]))
    return frames


def stream_glove(pb, api: Api, version, path: Path, every: int):
    """Live kinematics: one bidirectional stream for the hand. The first message names the model
    (resolved once for the whole stream) and what the frames carry; then each glove frame goes
    out at its recorded time (90 Hz) and its answer, the fingertips of the patient's model, comes
    back with the frame's seq. The latency printed is the client's: from sending the frame to
    receiving its answer; the server's own compute time is in the answer."""
    import threading
    import time

    frames = read_glove_trajectory(path)
    sent_at = {}
    done = threading.Event()

    def requests():
        yield pb.StreamKinematicsRequest(start=pb.StreamKinematicsStart(
            model=pb.ModelRef(version=version.name), modality=pb.MODALITY_CIRCULAR,
            input=pb.STREAM_INPUT_JOINT_ANGLES, include_tips=True))
        t0 = time.perf_counter()
        for seq, (t_s, angles) in enumerate(frames):
            delay = t0 + t_s - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            sent_at[seq] = time.perf_counter()
            yield pb.StreamKinematicsRequest(frame=pb.StreamFrame(
                seq=seq, device_time_s=t_s, joint_angles=pb.JointAngleFrame(values_rad=angles)))
        # Half-close once every answer is in: the server then ends the stream with OK.
        done.wait(STREAM_TIMEOUT_S)

    latencies, dropped, flagged = [], 0, 0
    answers = api.kinematics.StreamKinematics(requests(), timeout=STREAM_TIMEOUT_S)
    for message in answers:
        if message.HasField("ready"):
            say("live", f"streaming {len(frames)} glove frames at 90 Hz with {message.ready.model_version}")
            continue
        now = time.perf_counter()
        for a in message.answers:
            latency_ms = (now - sent_at[a.seq]) * 1e3
            latencies.append(latency_ms)
            dropped += a.dropped_frames
            flagged += a.outside_safe != 0
            if a.seq % every == 0:
                x, y, z = a.tip_poses[0:3]  # index tip, hand frame
                say("live", f"frame {a.seq:3d} t {a.device_time_s:5.3f} s: index tip ({x:.4f}, {y:.4f}, {z:.4f}) m, "
                            f"latency {latency_ms:.2f} ms (server compute {a.server_compute_s * 1e6:.1f} us)")
        if len(latencies) + dropped >= len(frames):
            done.set()
    done.set()
    latencies.sort()
    if len(latencies) + dropped != len(frames):
        raise RuntimeError(f"{len(latencies)} answers and {dropped} drops for {len(frames)} frames")
    p50 = latencies[len(latencies) // 2]
    p99 = latencies[min(len(latencies) - 1, math.ceil(0.99 * len(latencies)) - 1)]
    say("live", f"{len(latencies)} frames answered, {dropped} dropped, {flagged} outside the safe range: "
                f"latency p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {latencies[-1]:.2f} ms")


def show_out_of_range_refusal(pb, api: Api, version):
    """A pose outside the range of motion is refused with OUT_OF_RANGE, naming the joint and the
    limit; the ErrorInfo reason (JOINT_OUT_OF_ROM) is what a program should test. (Set
    `clamp` in the request to have it clamped instead.)"""
    try:
        api.kinematics.ForwardKinematics(pb.ForwardKinematicsRequest(
            model=pb.ModelRef(version=version.name),
            input=pb.PoseInput(q=pb.Coordinates(values=[
                pb.JointValue(joint=pb.JOINT_ID_INDEX_MCP_FE, value_rad=2.0)])),
        ), timeout=TIMEOUT_S)
    except grpc.RpcError as e:
        if e.code() != grpc.StatusCode.OUT_OF_RANGE:
            raise
        say("refused", describe_rpc_error(e))
        return
    raise RuntimeError("ForwardKinematics accepted an index MCP of 2.0 rad (115 deg), beyond its range")


def upload_recording(pb, api: Api, patient, path: Path):
    """Streams an IMU recording of the index PIP (both sensors' orientations): one header message,
    then the sample chunks. The server stores it when the stream ends, all or nothing."""
    header = pb.UploadRecordingRequest(header=pb.RecordingHeader(
        parent=patient.name, request_id=new_request_id(),
        joint=pb.JOINT_ID_INDEX_PIP, side=pb.SIDE_RIGHT))

    def messages():
        yield header
        # The file holds one UploadRecordingRequest per line in protobuf's JSON form
        # ({"chunk": {"sequence": ..., "orientations": [...]}}), as your sensor software would
        # produce them chunk by chunk.
        with path.open() as f:
            for line in f:
                if line.strip():
                    yield json_format.Parse(line, pb.UploadRecordingRequest())

    recording = api.calibration.UploadRecording(messages(), timeout=STREAM_TIMEOUT_S)
    say("recording", f"{recording.name}: {pb.RecordingKind.Name(recording.kind)}, "
                     f"{recording.sample_count} samples over {recording.duration_s:.2f} s")
    return recording


def identify_axis(pb, api: Api, recording):
    """The joint's axis as the recording shows it, with a quality grade; nothing is stored, so a
    clinician can look at the quality before deciding to apply it."""
    ident = api.calibration.IdentifyAxis(pb.IdentifyAxisRequest(name=recording.name), timeout=TIMEOUT_S)
    a = ident.axis
    say("identify", f"axis ({a.x:.4f}, {a.y:.4f}, {a.z:.4f}) in the proximal phalanx frame, "
                    f"{math.degrees(ident.angle_to_default_rad):.2f} deg from the default axis, "
                    f"{pb.CalibrationQuality.Name(ident.quality)}")
    return ident


def apply_calibration(pb, api: Api, recording):
    """A new model version whose index PIP turns about the identified axis. The version it starts
    from (here the latest) stays as it was: versions are never changed."""
    applied = api.calibration.ApplyCalibration(pb.ApplyCalibrationRequest(
        recording=recording.name, request_id=new_request_id(), changed_by=CHANGED_BY,
    ), timeout=TIMEOUT_S)
    say("calibrated", f"{applied.version.name} ({applied.version.provenance.reason})")
    return applied.version


def coordinates_at_rest(pb, api: Api, version):
    """The circular grasp's independent coordinates in the order session samples list them, each
    at the centre of its range: a forward kinematics call with no coordinates answers both."""
    fk = api.kinematics.ForwardKinematics(pb.ForwardKinematicsRequest(
        model=pb.ModelRef(version=version.name), modality=pb.MODALITY_CIRCULAR,
        input=pb.PoseInput(q=pb.Coordinates()), include_joint_angles=True,
    ), timeout=TIMEOUT_S)
    return [(v.joint, v.value_rad) for v in fk.q]


def fist_closures(pb, rest, peak_rad: float, closures=3, closure_s=2.0, pause_s=1.0, rate_hz=100.0,
                  chunk_samples=200):
    """Synthetic samples of `closures` fist closures, each closing and opening in closure_s and
    followed by a pause (the pause is what separates the repetitions in the session's metrics):
    the four MCP flexions go from 0 to peak_rad and back (the thumb MCP half as far), the other
    coordinates stay at rest. Yields (times, values) per chunk; values are row after row, in the
    order of `rest`."""
    flexed = {pb.JOINT_ID_INDEX_MCP_FE: 1.0, pb.JOINT_ID_MIDDLE_MCP_FE: 1.0, pb.JOINT_ID_RING_MCP_FE: 1.0,
              pb.JOINT_ID_LITTLE_MCP_FE: 1.0, pb.JOINT_ID_THUMB_MCP: 0.5}
    n = round(closures * (closure_s + pause_s) * rate_hz)
    for start in range(0, n, chunk_samples):
        times, values = [], []
        for k in range(start, min(n, start + chunk_samples)):
            t = k / rate_hz
            phase = t % (closure_s + pause_s)
            f = peak_rad * 0.5 * (1.0 - math.cos(2.0 * math.pi * phase / closure_s)) if phase < closure_s else 0.0
            times.append(t)
            values.extend(f * flexed[j] if j in flexed else centre for j, centre in rest)
        yield times, values


def record_session(pb, api: Api, patient, rest, start_time: Timestamp, peak_rad: float):
    """Starts a session of the right hand (the latest model version), streams its samples and
    returns the open session. Each chunk is acknowledged, in order, once it has been committed:
    after a dropped connection, GetSession's next_seq says which chunk to send next."""
    session = api.sessions.StartSession(pb.StartSessionRequest(
        parent=patient.name, request_id=new_request_id(), side=pb.SIDE_RIGHT,
        modality=pb.MODALITY_CIRCULAR, exercise="fist", sample_kind=pb.SAMPLE_KIND_COORDINATES,
        start_time=start_time,
    ), timeout=TIMEOUT_S)
    chunks = [pb.SessionChunk(session=session.name, seq=seq, t_s=times, values=values)
              for seq, (times, values) in enumerate(fist_closures(pb, rest, peak_rad))]
    # RecordSamples is bidirectional: chunks go out from the iterator while acks come back.
    acks = list(api.sessions.RecordSamples(iter(chunks), timeout=STREAM_TIMEOUT_S))
    if [a.seq for a in acks] != [c.seq for c in chunks]:
        raise RuntimeError(f"acknowledged seqs {[a.seq for a in acks]}, sent {[c.seq for c in chunks]}")
    say("recorded", f"{session.name}: {len(chunks)} chunks acknowledged, "
                    f"{acks[-1].session_sample_count} samples stored")
    return session


def close_session(pb, api: Api, session):
    """Closing computes the session's metrics once and stores them; a closed session is final."""
    closed = api.sessions.CloseSession(pb.CloseSessionRequest(name=session.name), timeout=TIMEOUT_S)
    index = next(f for f in closed.metrics.fingers if f.finger == pb.FINGER_INDEX)
    say("closed", f"{closed.sample_count} samples: index TAM {index.tam_deg:.1f} deg = "
                  f"{index.tam_percent_of_normal:.1f} % of {index.tam_normal_deg:.0f} deg "
                  f"({pb.TamGrade.Name(index.tam_grade)}), {closed.metrics.smoothness.repetitions} repetitions")
    return closed


def progress_query(pb, patient):
    """Which sessions and metrics: the right hand's, the index finger's TAM as % of normal."""
    return pb.GetProgressRequest(
        parent=patient.name, side=pb.SIDE_RIGHT,
        metrics=[pb.MetricSelector(kind=pb.METRIC_KIND_TAM_PERCENT, finger=pb.FINGER_INDEX)])


def read_progress(pb, api: Api, patient):
    """The metric over the closed sessions: baseline, change since and the trend per week."""
    progress = api.sessions.GetProgress(progress_query(pb, patient), timeout=TIMEOUT_S)
    for s in progress.series:
        say("progress", f"index TAM: {len(s.points)} sessions, baseline {s.baseline:.1f} {s.unit}, "
                        f"change {s.change_from_baseline:+.1f} {s.unit}, "
                        f"trend {s.trend.slope_per_week:+.2f} {s.unit}/week")
    return progress


def save_chart(pb, api: Api, patient, out: Path):
    """The same series as an SVG chart (with the normal band), written to a file."""
    chart = api.sessions.RenderProgressChart(pb.RenderProgressChartRequest(
        query=progress_query(pb, patient), width=800, height=480), timeout=TIMEOUT_S)
    out.write_text(chart.svg, encoding="utf-8")
    say("chart", f"{out} ({len(chart.svg.encode())} bytes, {chart.series_count} series)")


# --------------------------------------------------------------------------------------------


def run(pb, api: Api, args):
    check_key(pb, api)
    patient = create_patient(pb, api, args.reference)
    v1 = create_model(pb, api, patient, args.hand_length_m)

    fk = forward_kinematics(pb, api, v1, math.radians(45))
    target = next(t for t in fk.tips if t.finger == pb.FINGER_INDEX).pose.position
    inverse_kinematics(pb, api, v1, target)
    show_out_of_range_refusal(pb, api, v1)
    stream_glove(pb, api, v1, args.glove, args.print_every)

    recording = upload_recording(pb, api, patient, args.recording)
    identification = identify_axis(pb, api, recording)
    # Apply only a trustworthy axis; a POOR one asks for a new recording.
    if identification.quality not in (pb.CALIBRATION_QUALITY_GOOD, pb.CALIBRATION_QUALITY_ACCEPTABLE):
        raise RuntimeError("the recording did not determine the axis well enough to apply it")
    v2 = apply_calibration(pb, api, recording)

    # Three sessions one week apart, each closing the fist a little further, so the progress has
    # a trend to show. They are backdated for that; a live client leaves start_time out (now).
    rest = coordinates_at_rest(pb, api, v2)
    now = Timestamp()
    now.GetCurrentTime()
    week_s = 7 * 24 * 3600
    for i, peak_deg in enumerate((50, 65, 80)):
        start = Timestamp(seconds=now.seconds - (2 - i) * week_s)
        session = record_session(pb, api, patient, rest, start, math.radians(peak_deg))
        close_session(pb, api, session)

    read_progress(pb, api, patient)
    save_chart(pb, api, patient, args.chart)


def parse_args(argv):
    env = os.environ.get
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--addr", default=env("HANDMODEL_ADDR", "127.0.0.1:50051"),
                    help="server HOST:PORT (now %(default)s)")
    ap.add_argument("--key-file", type=Path,
                    help="file holding the API key (default: HANDMODEL_KEY, else the file HANDMODEL_KEY_FILE "
                         "names, else ./handmodel.db.key)")
    ap.add_argument("--tls-ca", type=Path, default=env("HANDMODEL_TLS_CA"),
                    help="PEM CA: connect with TLS (or HANDMODEL_TLS_CA)")
    ap.add_argument("--tls-domain", default=env("HANDMODEL_TLS_DOMAIN"),
                    help="server name in its certificate (or HANDMODEL_TLS_DOMAIN)")
    ap.add_argument("--tls-client-cert", type=Path, help="PEM client certificate (mutual TLS)")
    ap.add_argument("--tls-client-key", type=Path, help="PEM client key (mutual TLS)")
    ap.add_argument("--proto-dir", type=Path, default=HERE.parent / "proto", help="the repository's proto/ directory")
    ap.add_argument("--recording", type=Path, default=HERE / "recording_index_pip.jsonl",
                    help="the calibration recording to upload (JSON lines of UploadRecordingRequest chunks)")
    ap.add_argument("--glove", type=Path, default=HERE / "glove_fist_90hz.csv",
                    help="the glove trajectory to stream (CSV: t_s and 24 joint angles per row)")
    ap.add_argument("--print-every", type=int, default=15, help="print every Nth frame's answer and latency")
    ap.add_argument("--reference", default="EXAMPLE-0001", help="the patient's clinic reference")
    ap.add_argument("--hand-length-m", type=float, default=0.185, help="measured hand length, metres")
    ap.add_argument("--chart", type=Path, default=Path("progress.svg"), help="where to save the SVG chart")
    args = ap.parse_args(argv)
    if (args.tls_client_cert is None) != (args.tls_client_key is None):
        ap.error("--tls-client-cert and --tls-client-key go together")
    if args.tls_client_cert is not None and args.tls_ca is None:
        ap.error("--tls-client-cert needs --tls-ca")
    if not args.recording.is_file():
        ap.error(f"--recording {args.recording}: no such file")
    if not args.glove.is_file():
        ap.error(f"--glove {args.glove}: no such file")
    if args.print_every < 1:
        ap.error("--print-every must be >= 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        key = read_api_key(args.key_file)
        with tempfile.TemporaryDirectory(prefix="handmodel-stubs-") as stubs:
            pb = generate_stubs(args.proto_dir.resolve(), Path(stubs))
            with open_channel(args, key) as channel:
                run(pb, Api(pb, channel), args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except grpc.RpcError as e:
        print(f"error: a call failed: {describe_rpc_error(e)}", file=sys.stderr)
        return 1
    except RuntimeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print("done", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
