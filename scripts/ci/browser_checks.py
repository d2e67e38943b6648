#!/usr/bin/env python3
"""The progress chart and report as a person sees them, in a real browser.

Usage:
    python scripts/ci/browser_checks.py path/to/handmodel [--out target/browser]

Starts `handmodel serve` with a fresh database, creates a patient (right hand affected) with 26
weekly right-hand sessions and one left-hand session through gRPC, renders the default chart,
a many-series request (every metric of the index, 480 px wide) and the report, and opens each
in headless Chromium (selenium, chromedriver). From the browser's own layout (getBBox of every
<text>, in the SVG's coordinates) it checks that no two labels overlap and that no text leaves
its panel's <rect class="panel-frame">, that every text is drawn in DejaVu Sans at 9 px or more,
prints the report with `chromium --headless --print-to-pdf` and checks with `pdfinfo` that it
has at most two A4 pages. Screenshots and the PDF go to --out. Prints one line per check and
exits 1 if any failed.

Needs: chromium, chromedriver, pdfinfo (poppler-utils), fonts-dejavu-core, and the Python
packages of scripts/ci/browser_requirements.txt (scripts/ci/browser_checks.sh installs them).
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import grpc

REPO = Path(__file__).resolve().parents[2]
PROTO_DIR = REPO / "proto"
CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--hide-scrollbars",
]
T0_S = 1_767_600_000  # 2026-01-05 08:00 UTC, a Monday
WEEK_S = 7 * 86_400
SESSIONS = 26

failures: list[str] = []


def log(msg: str) -> None:
    print(f"browser: {msg}", flush=True)


def check(ok: bool, what: str) -> None:
    log(("ok   " if ok else "FAIL ") + what)
    if not ok:
        failures.append(what)


def stubs(out: Path):
    protos = sorted(str(p.relative_to(PROTO_DIR)) for p in (PROTO_DIR / "handmodel" / "v1").glob("*.proto"))
    r = subprocess.run([sys.executable, "-m", "grpc_tools.protoc", f"-I{PROTO_DIR}", f"--python_out={out}",
                        f"--grpc_python_out={out}", *protos], capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"protoc failed: {r.stderr}")
    sys.path.insert(0, str(out))
    import importlib
    return {n: importlib.import_module(f"handmodel.v1.{n}") for n in
            ("common_pb2", "patient_pb2", "patient_pb2_grpc", "model_pb2", "model_pb2_grpc", "session_pb2",
             "session_pb2_grpc")}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(binary: Path, work: Path):
    db = work / "handmodel.db"
    addr = f"127.0.0.1:{free_port()}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("HANDMODEL_")}
    logf = open(work / "server.log", "wb")
    proc = subprocess.Popen([str(binary), "serve", "--listen", addr, "--database", str(db)],
                            stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
    key_file = Path(str(db) + ".key")
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            sys.exit(f"server exited: {(work / 'server.log').read_text(errors='replace')[-2000:]}")
        if key_file.exists():
            try:
                with socket.create_connection(("127.0.0.1", int(addr.rsplit(":", 1)[1])), timeout=0.5):
                    break
            except OSError:
                pass
        time.sleep(0.1)
    return proc, addr, key_file.read_text().strip()


def minimum_jerk(u: float) -> float:
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10 - 15 * u + 6 * u * u)


def session_samples(scale: float, noise_seed: int, spread: float, closures: int = 4):
    """Joint-angle samples at 100 Hz: `closures` fist closures (1 s flex, 1 s extend) of every
    long finger (MCP, PIP, DIP) and the thumb, the angles `scale` of a full fist (less for the
    fingers further from the index by `spread` each)."""
    full = {"MCP": 80.0, "PIP": 95.0, "DIP": 70.0, "TMC": 25.0, "TMCAA": 0.0, "TMCP": 45.0, "TIP": 70.0}
    t, rows = [], []
    n = closures * 200 + 1
    state = noise_seed or 1
    for i in range(n):
        ti = i / 100.0
        k, w = divmod(ti, 2.0)
        f = minimum_jerk(w) if w < 1.0 else 1.0 - minimum_jerk(w - 1.0)
        row = [0.0] * 24
        for finger in range(4):
            base = finger * 5
            g = scale * (1.0 - spread * finger) * f
            row[base + 1] = math.radians(full["MCP"] * g)
            row[base + 3] = math.radians(full["PIP"] * g)
            row[base + 4] = math.radians(full["DIP"] * g)
        row[20] = math.radians(full["TMC"] * scale * f)
        row[22] = math.radians(full["TMCP"] * scale * f)
        row[23] = math.radians(full["TIP"] * scale * f)
        state = (state * 1103515245 + 12345) % (1 << 31)
        jitter = math.radians(0.3) * (state / (1 << 31) - 0.5)
        row = [v + jitter if v else v for v in row]
        t.append(ti)
        rows.extend(row)
    return t, rows


def create_data(mods, channel, key):
    md = [("authorization", f"Bearer {key}")]
    c, p, m, s = mods["common_pb2"], mods["patient_pb2"], mods["model_pb2"], mods["session_pb2"]
    patients = mods["patient_pb2_grpc"].PatientServiceStub(channel)
    models = mods["model_pb2_grpc"].ModelServiceStub(channel)
    sessions = mods["session_pb2_grpc"].SessionServiceStub(channel)
    patient = patients.CreatePatient(p.CreatePatientRequest(patient=p.Patient(
        clinic_reference="BR-0001", affected_hands=p.AFFECTED_HANDS_RIGHT)), metadata=md, timeout=10).name
    for side in (c.SIDE_RIGHT, c.SIDE_LEFT):
        models.CreateModelVersion(m.CreateModelVersionRequest(
            parent=patient, spec=m.ModelSpec(side=side, hand_length_m=0.185), changed_by="browser-check",
            reason="intake"), metadata=md, timeout=10)

    def record(side, start_s, scale, seed, spread):
        from google.protobuf.timestamp_pb2 import Timestamp
        started = sessions.StartSession(s.StartSessionRequest(
            parent=patient, side=side, modality=c.MODALITY_CIRCULAR, exercise="fist",
            sample_kind=s.SAMPLE_KIND_JOINT_ANGLES, start_time=Timestamp(seconds=start_s)),
            metadata=md, timeout=10)
        t, values = session_samples(scale, seed, spread)
        chunk = s.SessionChunk(session=started.name, seq=0, t_s=t, values=values)
        acks = list(sessions.RecordSamples(iter([chunk]), metadata=md, timeout=30))
        check(len(acks) == 1, f"session {started.name}: chunk acknowledged")
        closed = sessions.CloseSession(s.CloseSessionRequest(name=started.name), metadata=md, timeout=30)
        return closed

    first = None
    for week in range(SESSIONS):
        closed = record(c.SIDE_RIGHT, T0_S + week * WEEK_S, 0.35 + 0.02 * week, week + 7, 0.1)
        first = first or closed
    check(first.metrics.smoothness.repetitions == 4,
          f"four closures count 4 repetitions (got {first.metrics.smoothness.repetitions})")
    record(c.SIDE_LEFT, T0_S + 3600, 1.0, 3, 0.0)
    return patient, sessions, md


def layout_of(driver):
    """Every <text> of every inline SVG: its box (getBBox, SVG coordinates), the panel rect it
    sits in (or None), its computed font family and size."""
    return driver.execute_script("""
        const out = [];
        document.querySelectorAll('svg').forEach((svg, s) => {
          svg.querySelectorAll('text').forEach(t => {
            const b = t.getBBox();
            const g = t.closest('g.panel');
            let panel = null;
            if (g) {
              const r = g.querySelector('rect.panel-frame').getBBox();
              panel = [r.x, r.y, r.width, r.height];
            }
            const cs = getComputedStyle(t);
            out.push({svg: s, text: t.textContent, box: [b.x, b.y, b.width, b.height], panel,
                      family: cs.fontFamily, size: parseFloat(cs.fontSize)});
          });
        });
        return out;""")


def check_layout(driver, name: str):
    texts = layout_of(driver)
    check(len(texts) > 10, f"{name}: {len(texts)} texts laid out")
    eps = 0.5
    outside = []
    for t in texts:
        x, y, w, h = t["box"]
        if t["panel"]:
            px, py, pw, ph = t["panel"]
            if x < px - eps or y < py - eps or x + w > px + pw + eps or y + h > py + ph + eps:
                outside.append(t)
    check(not outside, f"{name}: no text leaves its panel"
          + ("" if not outside else f" ({outside[:3]})"))
    overlaps = []
    for i, a in enumerate(texts):
        ax, ay, aw, ah = a["box"]
        for b in texts[i + 1:]:
            if a["svg"] != b["svg"]:
                continue
            bx, by, bw, bh = b["box"]
            if ax + eps < bx + bw and bx + eps < ax + aw and ay + eps < by + bh and by + eps < ay + ah:
                overlaps.append((a["text"], b["text"]))
    check(not overlaps, f"{name}: no two labels overlap" + ("" if not overlaps else f" ({overlaps[:5]})"))
    fonts = {t["family"] for t in texts}
    check(all("DejaVu Sans" in f for f in fonts), f"{name}: font family {fonts}")
    small = [t for t in texts if t["size"] < 9.0]
    check(not small, f"{name}: every text >= 9 px" + ("" if not small else f" ({small[:3]})"))


def open_page(driver, path: Path, width: int, height: int):
    driver.set_window_size(width, height)
    driver.get(path.as_uri())
    driver.execute_script("return document.fonts.ready.then(() => true)")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("binary", type=Path)
    ap.add_argument("--out", type=Path, default=REPO / "target" / "browser")
    args = ap.parse_args()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    chromedriver = shutil.which("chromedriver")
    if not (chromium and chromedriver and shutil.which("pdfinfo")):
        log("FAIL chromium, chromedriver and pdfinfo are needed (scripts/ci/browser_checks.sh installs them)")
        return 1

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    work = Path(tempfile.mkdtemp(prefix="hm-browser-"))
    (work / "stubs").mkdir()
    mods = stubs(work / "stubs")
    proc, addr, key = start_server(args.binary.resolve(), work)
    driver = None
    try:
        channel = grpc.insecure_channel(addr, options=[("grpc.max_receive_message_length", 64 << 20)])
        grpc.channel_ready_future(channel).result(timeout=30)
        patient, sessions, md = create_data(mods, channel, key)
        s = mods["session_pb2"]
        c = mods["common_pb2"]
        query = s.GetProgressRequest(parent=patient, side=c.SIDE_RIGHT)

        t0 = time.monotonic()
        default = sessions.RenderProgressChart(s.RenderProgressChartRequest(query=query), metadata=md, timeout=30)
        chart_ms = (time.monotonic() - t0) * 1000
        log(f"default chart: {len(default.svg)} bytes, {default.panel_count} panels, {default.height} px high, "
            f"rendered in {chart_ms:.0f} ms (26 sessions, through gRPC)")
        check(default.panel_count == 7, f"default chart has 7 panels (got {default.panel_count})")
        many_q = s.GetProgressRequest(parent=patient, side=c.SIDE_RIGHT, finger=c.FINGER_INDEX)
        many = sessions.RenderProgressChart(s.RenderProgressChartRequest(query=many_q, width=480), metadata=md,
                                            timeout=30)
        check(many.series_count > 12, f"many-series request: {many.series_count} series in {many.panel_count} panels")
        t0 = time.monotonic()
        report = sessions.RenderProgressReport(s.RenderProgressReportRequest(query=query), metadata=md, timeout=30)
        report_ms = (time.monotonic() - t0) * 1000
        log(f"report: {len(report.html)} bytes, {report.session_count} sessions, {report.table_rows} table rows, "
            f"rendered in {report_ms:.0f} ms")
        check(report.session_count == SESSIONS and report.table_rows == SESSIONS,
              f"report covers {SESSIONS} sessions in {SESSIONS} rows")

        files = {"default-chart": (out / "default-chart.svg", default.svg, 800, default.height),
                 "many-series-480": (out / "many-series-480.svg", many.svg, 480, many.height),
                 "report": (out / "report.html", report.html, 820, 1200)}
        for path, text, _, _ in files.values():
            path.write_text(text, encoding="utf-8")

        profile = work / "chromium-profile"
        options = webdriver.ChromeOptions()
        options.binary_location = chromium
        for flag in CHROMIUM_FLAGS + [f"--user-data-dir={profile}"]:
            options.add_argument(flag)
        driver = webdriver.Chrome(service=Service(executable_path=chromedriver), options=options)
        for name, (path, _, width, height) in files.items():
            open_page(driver, path, width + 20, min(int(height) + 200, 8000))
            check_layout(driver, name)
            shot = out / f"{name}.png"
            if name == "report":
                driver.set_window_size(820, int(driver.execute_script("return document.body.scrollHeight")) + 40)
            driver.save_screenshot(str(shot))
            log(f"screenshot {shot}")
        driver.quit()
        driver = None

        pdf = out / "report.pdf"
        r = subprocess.run([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={work / 'print-profile'}",
                            "--no-pdf-header-footer", f"--print-to-pdf={pdf}", files["report"][0].as_uri()],
                           capture_output=True, text=True, timeout=120)
        check(r.returncode == 0 and pdf.exists(), f"report printed to {pdf} ({r.returncode})")
        info = subprocess.run(["pdfinfo", str(pdf)], capture_output=True, text=True).stdout
        pages = next((int(line.split()[-1]) for line in info.splitlines() if line.startswith("Pages:")), -1)
        size = next((line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("Page size:")), "")
        log(f"report PDF: {pages} pages, {size}")
        check(1 <= pages <= 2, f"report prints on at most two pages (got {pages})")
        check("(A4)" in size, f"report pages are A4 ({size})")
    finally:
        if driver is not None:
            driver.quit()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    log(f"{'all checks passed' if not failures else str(len(failures)) + ' failed'}; files in {out}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
