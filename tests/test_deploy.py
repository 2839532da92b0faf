"""The deployment files: deploy/systemd, deploy/container, deploy/compose, deploy/k8s.

Every file is parsed and checked against the others and against the code (flag and variable names
from server/exogate/src, the ONNX Runtime library name, the models in models/repository, the
Zenoh version in Cargo.lock). Where this machine has the tool, the real one runs as well:
`systemd-analyze verify` and `security`, `systemd-sysusers`, `promtool check config`,
`kubectl kustomize`. The unit's MemoryDenyWriteExecute= and SystemCallFilter= are tried on the
real server (`$EXOGATE_BIN`, else target/release/exogate, else target/debug/exogate, with the venv's
libonnxruntime): under a seccomp filter with systemd's MemoryDenyWriteExecute rule, and under
strace against the unit's system-call sets. The secure defaults of compose and Kubernetes (TLS,
mTLS, the admin token from files, protected reads, loopback ports) are checked on the files, the
compose file's lab PKI commands are run (openssl), and the server is started with what they make.
No container engine and no cluster are needed; everything binds 127.0.0.1 only.

A missing tool skips its test, except under `make test` (EXOGATE_STRICT_TESTS=1, which installs
them): there a missing systemd-analyze, systemd-sysusers, promtool, strace or server binary fails.
kubectl, which no Debian repository ships, only ever skips.

Run: .venv/bin/python -m pytest -q tests/test_deploy.py   (needs PyYAML)
"""

from __future__ import annotations

import ctypes
import http.client
import http.server
import json
import os
import platform
import queue
import re
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
SYSTEMD = DEPLOY / "systemd"
CONTAINER = DEPLOY / "container"
COMPOSE = DEPLOY / "compose"
K8S = DEPLOY / "k8s"
MODELS = REPO / "models" / "repository"

# `exogate serve` flags (and their environment twins) that the deployment files may use before
# they show up in server/exogate/src: the union with what the source declares is accepted.
NEW_SERVE_FLAGS = {
    "--routing": "EXOGATE_ROUTING",
    "--admin-token-file": "EXOGATE_ADMIN_TOKEN_FILE",
    "--protect-read": "EXOGATE_PROTECT_READ",
    "--tls-cert": "EXOGATE_TLS_CERT",
    "--tls-key": "EXOGATE_TLS_KEY",
    "--tls-client-ca": "EXOGATE_TLS_CLIENT_CA",
    "--watch-interval-s": "EXOGATE_WATCH_INTERVAL_S",
}
NEW_SERVE_ENV = set(NEW_SERVE_FLAGS.values()) | {"EXOGATE_ADMIN_TOKEN"}
OTHER_ENV = {"ORT_DYLIB_PATH", "RUST_LOG"}


def need(ok: bool, why: str) -> None:
    """Skips the test when `ok` is false; under `make test` (EXOGATE_STRICT_TESTS=1) fails."""
    if not ok:
        if os.environ.get("EXOGATE_STRICT_TESTS") == "1":
            pytest.fail(f"{why} (make test installs it)")
        pytest.skip(why)


# ------------------------------------------------------------------------------------------------
# Helpers: names from the code, parsers.


def _rust_sources() -> list[Path]:
    return sorted((REPO / "server" / "exogate" / "src").rglob("*.rs"))


def known_env() -> set[str]:
    names: set[str] = set()
    for f in _rust_sources():
        names |= set(re.findall(r'\benv\s*=\s*"([A-Z0-9_]+)"', f.read_text()))
    assert {"EXOGATE_REPOSITORY", "EXOGATE_HTTP_ADDR"} <= names, "env names not found in the source"
    return names | NEW_SERVE_ENV | OTHER_ENV


def known_flags() -> set[str]:
    """Long flags of every clap struct in server/exogate/src (field names, or `long = "..."`)."""
    flags: set[str] = set()
    for f in _rust_sources():
        lines = f.read_text().splitlines()
        for i, line in enumerate(lines):
            s = line.strip()
            if not (s.startswith("#[arg(") and re.search(r"\blong\b", s)):
                continue
            explicit = re.search(r'\blong\s*=\s*"([a-z0-9-]+)"', s)
            if explicit:
                flags.add("--" + explicit.group(1))
                continue
            for nxt in lines[i + 1 :]:
                n = nxt.strip()
                if n.startswith(("#[", "///", "//")):
                    continue
                m = re.match(r"(?:pub(?:\([a-z]+\))?\s+)?([a-z_][a-z0-9_]*)\s*:", n)
                if m:
                    flags.add("--" + m.group(1).replace("_", "-"))
                break
    assert {"--repository", "--grpc-addr", "--zenoh-config"} <= flags, "flags not found in the source"
    return flags | set(NEW_SERVE_FLAGS)


def dylib_name() -> str:
    src = (REPO / "server" / "ort" / "src" / "lib.rs").read_text()
    m = re.search(r'pub const DYLIB_NAME: &str = "([^"]+)"', src)
    assert m, "DYLIB_NAME not found in server/ort/src/lib.rs"
    return m.group(1)


def ort_version() -> str:
    m = re.fullmatch(r"libonnxruntime\.so\.(\d+\.\d+\.\d+)", dylib_name())
    assert m
    return m.group(1)


def repository_bundles() -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for model in sorted(p for p in MODELS.iterdir() if p.is_dir()):
        versions = sorted(int(v.name) for v in model.iterdir() if v.is_dir() and v.name.isdigit())
        if versions:
            out[model.name] = versions
    assert out, "no bundles in models/repository"
    return out


def json5_load(text: str):
    """JSON5 as these files write it: comments, bare keys, trailing commas, double quotes."""
    out, i, n = [], 0, len(text)
    while i < n:
        c = text[i]
        if c == '"':
            j = i + 1
            while text[j] != '"':
                j += 2 if text[j] == "\\" else 1
            out.append(text[i : j + 1])
            i = j + 1
        elif text.startswith("//", i):
            j = text.find("\n", i)
            i = n if j < 0 else j
        elif text.startswith("/*", i):
            i = text.index("*/", i) + 2
        else:
            out.append(c)
            i += 1
    s = "".join(out)
    s = re.sub(r"([{,]\s*)([A-Za-z_$][\w$]*)\s*:", r'\1"\2":', s)
    s = re.sub(r",(\s*[}\]])", r"\1", s)
    return json.loads(s)


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"key outside a section: {line}"
        key, sep, value = line.partition("=")
        assert sep, f"not KEY=VALUE: {line}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def parse_env_file(path: Path) -> tuple[dict[str, str], set[str]]:
    """Set variables, and the names of the commented-out examples (`#NAME=value`)."""
    values, examples = {}, set()
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line:
            continue
        m = re.fullmatch(r"#\s*([A-Z][A-Z0-9_]*)=.*", line)
        if m:
            examples.add(m.group(1))
            continue
        if line.startswith("#"):
            continue
        m = re.fullmatch(r"([A-Z][A-Z0-9_]*)=(.*)", line)
        assert m, f"{path.name}: not NAME=value: {line!r}"
        assert not re.search(r"\$|`", m.group(2)), f"{path.name}: no expansion in env files: {line!r}"
        values[m.group(1)] = m.group(2)
    return values, examples


def port_of(addr: str) -> int:
    return int(addr.rsplit(":", 1)[1])


# ------------------------------------------------------------------------------------------------
# systemd


UNIT_PATH = SYSTEMD / "exogate.service"
ENV_PATH = SYSTEMD / "exogate.env"
SYSUSERS_PATH = SYSTEMD / "exogate.sysusers"


def unit() -> dict[str, dict[str, list[str]]]:
    return parse_unit(UNIT_PATH.read_text())


def unit_env(svc: dict[str, list[str]]) -> dict[str, str]:
    env = {}
    for value in svc.get("Environment", []):
        for item in shlex.split(value):
            k, _, v = item.partition("=")
            env[k] = v
    return env


def test_unit_is_hardened_as_specified():
    u = unit()
    svc = u["Service"]

    def last(key):
        assert key in svc, f"{key}= missing from exogate.service"
        return svc[key][-1]

    expected = {
        "Type": "exec",
        "Restart": "on-failure",
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "PrivateDevices": "yes",
        "MemoryDenyWriteExecute": "yes",
        "StateDirectory": "exogate",
        "EnvironmentFile": "/etc/exogate/exogate.env",
        "LoadCredential": "admin-token:/etc/exogate/admin-token",
    }
    for key, value in expected.items():
        assert last(key) == value, f"{key}={last(key)}, expected {value}"
    assert svc["CapabilityBoundingSet"] == [""], "CapabilityBoundingSet= must be empty"
    assert svc.get("AmbientCapabilities", [""]) == [""]
    assert set(last("RestrictAddressFamilies").split()) == {"AF_INET", "AF_INET6", "AF_UNIX"}
    filters = svc["SystemCallFilter"]
    assert filters[0].split() == ["@system-service"], "the first SystemCallFilter= is the allow list"
    assert "/var/lib/exogate/models" in " ".join(svc["ReadOnlyPaths"]).split()

    # A dedicated user: dynamic, or a system user from the sysusers.d file.
    if svc.get("DynamicUser", ["no"])[-1] != "yes":
        user = last("User")
        assert user != "root"
        sysusers = [line.split() for line in SYSUSERS_PATH.read_text().splitlines() if line[:1] == "u"]
        assert [e[1] for e in sysusers] == [user], "User= must be the sysusers.d file's user"

    # ExecStart: the binary, `serve`, the admin token from the credential, known flags only.
    argv = shlex.split(last("ExecStart"))
    assert argv[0] == "/usr/local/bin/exogate" and argv[1] == "serve", argv
    flags = known_flags()
    for arg in argv[2:]:
        if arg.startswith("--"):
            assert arg.split("=")[0] in flags, f"unknown flag {arg} on ExecStart"
    token = argv[argv.index("--admin-token-file") + 1]
    cred_name = last("LoadCredential").split(":")[0]
    assert token == "${CREDENTIALS_DIRECTORY}/" + cred_name

    # The defaults in the unit and the example env file agree with the sandbox's paths.
    env_file, examples = parse_env_file(ENV_PATH)
    for env in (unit_env(svc), env_file):
        repo = Path(env["EXOGATE_REPOSITORY"])
        assert any(
            repo == Path(p) or Path(p) in repo.parents
            for p in " ".join(svc["ReadOnlyPaths"]).split()
        ), f"{repo} is not under ReadOnlyPaths="
        assert Path(env["ORT_DYLIB_PATH"]).name == dylib_name()
    assert Path(unit_env(svc)["EXOGATE_REPOSITORY"]).is_relative_to("/var/lib/" + last("StateDirectory"))

    # Every variable the env file sets or shows is one the server knows.
    names = known_env()
    unknown = (set(env_file) | examples | set(unit_env(svc))) - names
    assert not unknown, f"unknown variables in the unit / exogate.env: {sorted(unknown)}"
    assert set(NEW_SERVE_ENV) - {"EXOGATE_ADMIN_TOKEN", "EXOGATE_ADMIN_TOKEN_FILE"} <= set(env_file) | examples, (
        "exogate.env should show every new setting"
    )
    assert u["Install"]["WantedBy"] == ["multi-user.target"]


def test_the_env_file_is_secure_by_default():
    """The example env file does not serve plaintext on the network, and protects the reads."""
    import ipaddress

    env, _ = parse_env_file(ENV_PATH)
    tls = "EXOGATE_TLS_CERT" in env and "EXOGATE_TLS_KEY" in env
    for name in ("EXOGATE_GRPC_ADDR", "EXOGATE_HTTP_ADDR"):
        host = env[name].rsplit(":", 1)[0].strip("[]")
        assert tls or ipaddress.ip_address(host).is_loopback, (
            f"{name}={env[name]}: plaintext on a network interface (set the TLS files first)"
        )
    assert env.get("EXOGATE_PROTECT_READ") == "true", "the read endpoints must need the admin token"


def _systemd_analyze() -> str:
    exe = shutil.which("systemd-analyze")
    need(exe is not None, "systemd-analyze not installed")
    return exe


def _unit_copy(tmp_path: Path, text: str | None = None) -> Path:
    """The unit with its ExecStart binary replaced by an executable that exists here."""
    binary = tmp_path / "exogate"
    if not binary.exists():
        shutil.copy(shutil.which("true") or "/bin/true", binary)
        binary.chmod(0o755)
    text = UNIT_PATH.read_text() if text is None else text
    assert "/usr/local/bin/exogate " in text
    path = tmp_path / "exogate.service"
    path.write_text(text.replace("/usr/local/bin/exogate ", f"{binary} "))
    return path


def _verify(exe: str, path: Path) -> tuple[int, list[str]]:
    help_text = subprocess.run([exe, "--help"], capture_output=True, text=True).stdout
    args = [exe, "verify", "--man=no"]
    if "--recursive-errors" in help_text:
        args.append("--recursive-errors=no")
    r = subprocess.run([*args, str(path)], capture_output=True, text=True, timeout=60)
    lines = (r.stdout + r.stderr).splitlines()
    # Only what is said about this unit counts (not about units elsewhere on this machine).
    about_unit = [line for line in lines if str(path) in line or path.name in line]
    return r.returncode, about_unit


def test_unit_passes_systemd_analyze_verify(tmp_path):
    exe = _systemd_analyze()
    rc, complaints = _verify(exe, _unit_copy(tmp_path))
    assert rc == 0 and not complaints, "\n".join(complaints)

    # The check sees what it must: an unknown key and a bad value are only warnings (exit 0).
    broken = tmp_path / "broken"
    broken.mkdir()
    text = UNIT_PATH.read_text().replace("ProtectSystem=strict", "ProtectSystem=stricter")
    text = text.replace("[Service]\n", "[Service]\nNoSuchSetting=1\n")
    rc, complaints = _verify(exe, _unit_copy(broken, text))
    assert any("NoSuchSetting" in c for c in complaints), complaints
    assert any("stricter" in c for c in complaints), complaints


def test_unit_security_exposure_is_low(tmp_path):
    exe = _systemd_analyze()
    need("--offline" in subprocess.run([exe, "--help"], capture_output=True, text=True).stdout,
         "systemd-analyze security --offline needs systemd >= 250")
    path = _unit_copy(tmp_path)
    r = subprocess.run(
        [exe, "security", "--offline=yes", "--threshold=20", "--no-pager", str(path)],
        capture_output=True, text=True, timeout=60,
    )
    summary = [line for line in r.stdout.splitlines() if "Overall exposure" in line]
    assert r.returncode == 0, f"exposure above 2.0: {summary or r.stdout[-2000:]} {r.stderr}"
    assert summary, r.stdout[-2000:]


def test_sysusers_file_creates_the_user(tmp_path):
    exe = shutil.which("systemd-sysusers")
    need(exe is not None, "systemd-sysusers not installed")
    (tmp_path / "etc").mkdir()
    r = subprocess.run([exe, f"--root={tmp_path}", str(SYSUSERS_PATH)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    passwd = (tmp_path / "etc" / "passwd").read_text().splitlines()
    entry = [line.split(":") for line in passwd if line.startswith("exogate:")]
    assert len(entry) == 1, passwd
    name, _, uid, gid, _, home, shell = entry[0]
    assert 0 < int(uid) < 1000 and home == "/var/lib/exogate" and shell.endswith("nologin")
    assert any(line.startswith(f"exogate:x:{gid}:") for line in (tmp_path / "etc" / "group").read_text().splitlines())


# ------------------------------------------------------------------------------------------------
# Container


CONTAINERFILE = CONTAINER / "Containerfile"
DOCKERIGNORE = CONTAINER / "Containerfile.dockerignore"


class Stage:
    def __init__(self, base: str, name: str | None):
        self.base, self.name = base, name
        self.instructions: list[tuple[str, str]] = []
        self.args: dict[str, str] = {}

    def all(self, op: str) -> list[str]:
        return [rest for o, rest in self.instructions if o == op]


def containerfile() -> tuple[dict[str, str], list[Stage]]:
    """(global ARG defaults, stages) with continuation lines joined and comments dropped."""
    joined, buf = [], ""
    for raw in CONTAINERFILE.read_text().splitlines():
        s = raw.strip()
        if s.startswith("#") or (not s and not buf):
            continue
        if s.endswith("\\"):
            buf += s[:-1].strip() + " "
            continue
        joined.append(buf + s)
        buf = ""
    assert not buf, "dangling line continuation"
    global_args: dict[str, str] = {}
    stages: list[Stage] = []
    for line in joined:
        op, _, rest = line.partition(" ")
        op, rest = op.upper(), rest.strip()
        if op == "FROM":
            m = re.fullmatch(r"(?:--platform=\S+\s+)?(\S+)(?:\s+AS\s+(\S+))?", rest, re.IGNORECASE)
            assert m, line
            stages.append(Stage(m.group(1), m.group(2)))
            continue
        if op == "ARG":
            name, _, default = rest.partition("=")
            if not stages:
                global_args[name] = default
            else:
                stages[-1].args[name] = default or global_args.get(name, "")
        assert stages or op == "ARG", f"{op} before the first FROM"
        if stages:
            stages[-1].instructions.append((op, rest))
    return global_args, stages


def substitute(text: str, args: dict[str, str]) -> str:
    return re.sub(r"\$\{?([A-Za-z_][A-Za-z0-9_]*)\}?", lambda m: args.get(m.group(1), m.group(0)), text)


def image_env(stage: Stage) -> dict[str, str]:
    env = {}
    for rest in stage.all("ENV"):
        for item in shlex.split(rest):
            k, _, v = item.partition("=")
            env[k] = substitute(v, stage.args)
    return env


def image_uid() -> int:
    _, stages = containerfile()
    user = stages[-1].all("USER")[-1]
    return int(user.split(":")[0])


def healthcheck_command() -> str:
    _, stages = containerfile()
    hc = stages[-1].all("HEALTHCHECK")
    assert len(hc) == 1, "one HEALTHCHECK in the runtime stage"
    opts, sep, cmd = hc[0].partition(" CMD ")
    assert sep or hc[0].startswith("CMD "), hc[0]
    return cmd if sep else hc[0][4:]


def test_containerfile_stages_and_runtime():
    global_args, stages = containerfile()
    assert global_args.get("ORT_VERSION") == ort_version(), "ORT_VERSION must be the pinned ONNX Runtime"
    assert len(stages) >= 2
    builder = stages[0]
    assert builder.base.split("/")[-1] == "rust:1-bookworm" and builder.name
    assert any("cargo build --release --locked -p exogate" in r for r in builder.all("RUN"))

    runtime = stages[-1]
    assert runtime.base.split("/")[-1] == "debian:bookworm-slim"
    runs = " ".join(runtime.all("RUN"))
    assert not re.search(r"\b(pip|python3|cargo|rustc|gcc)\b", runs), "no toolchains in the runtime stage"

    # ONNX Runtime: the wheel's library, taken in a stage of its own, where ORT_DYLIB_PATH says.
    ort_stages = [s for s in stages if any("onnxruntime==" in r for r in s.all("RUN"))]
    assert len(ort_stages) == 1 and ort_stages[0] is not runtime
    ort_stage = ort_stages[0]
    ort_runs = substitute(" ".join(ort_stage.all("RUN")), ort_stage.args)
    assert f"onnxruntime=={ort_version()}" in ort_runs and "python3-venv" in ort_runs
    assert f"onnxruntime/capi/{dylib_name()}" in ort_runs
    env = image_env(runtime)
    copies = [substitute(c, runtime.args).split() for c in runtime.all("COPY")]
    lib_copies = [c for c in copies if c[0] == f"--from={ort_stage.name}"]
    assert len(lib_copies) == 1 and Path(lib_copies[0][1]).name == dylib_name()
    dest = lib_copies[0][-1]
    lib_path = dest if not dest.endswith("/") else dest + dylib_name()
    assert env["ORT_DYLIB_PATH"] == lib_path
    bin_copies = [c for c in copies if c[0] == f"--from={builder.name}"]
    entry = json.loads(runtime.all("ENTRYPOINT")[-1])
    assert [c[-1] for c in bin_copies] == [entry[0]], "ENTRYPOINT is the binary from the builder"
    assert json.loads(runtime.all("CMD")[-1]) == ["serve"]

    # Models at /models; the server listens on every interface; names it knows.
    assert ["models/repository", "/models"] in [c for c in copies if not c[0].startswith("--")]
    assert env["EXOGATE_REPOSITORY"] == "/models"
    assert env["EXOGATE_GRPC_ADDR"].startswith("0.0.0.0:") and env["EXOGATE_HTTP_ADDR"].startswith("0.0.0.0:")
    unknown = set(env) - known_env()
    assert not unknown, unknown

    # Ports: gRPC, HTTP and the Zenoh peer of the image's own configuration.
    exposed = {int(p.split("/")[0]) for rest in runtime.all("EXPOSE") for p in rest.split()}
    zenoh_dest = env["EXOGATE_ZENOH_CONFIG"]
    zenoh_src = [c[0] for c in copies if c[-1] == zenoh_dest]
    assert zenoh_src, "EXOGATE_ZENOH_CONFIG must be a file the image copies in"
    zenoh = json5_load((REPO / zenoh_src[0]).read_text())
    zenoh_ports = {port_of(e) for e in zenoh["listen"]["endpoints"]}
    assert zenoh["scouting"]["multicast"]["enabled"] is False
    assert exposed == {50051, 8080, 7447} == {port_of(env["EXOGATE_GRPC_ADDR"]), port_of(env["EXOGATE_HTTP_ADDR"])} | zenoh_ports

    # A non-root user the image creates, by number (so that runAsNonRoot can check it).
    uid = image_uid()
    assert uid != 0
    assert re.search(rf"useradd\b[^&;]*--uid {uid}\b", runs), "USER must be created in the runtime stage"
    assert "/live" in healthcheck_command()


def _glob_regex(pattern: str) -> re.Pattern:
    out, i = "", 0
    while i < len(pattern):
        if pattern.startswith("**/", i):
            out, i = out + "(?:.*/)?", i + 3
        elif pattern.startswith("**", i):
            out, i = out + ".*", i + 2
        elif pattern[i] == "*":
            out, i = out + "[^/]*", i + 1
        elif pattern[i] == "?":
            out, i = out + "[^/]", i + 1
        else:
            out, i = out + re.escape(pattern[i]), i + 1
    return re.compile(out)


def dockerignore() -> list[tuple[bool, re.Pattern]]:
    rules = []
    for raw in DOCKERIGNORE.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        rules.append((negate, _glob_regex(line.lstrip("!").strip("/"))))
    return rules


def ignored(path: str, rules) -> bool:
    """Docker's rule: the last pattern that matches the path or one of its parents decides."""
    parts = path.split("/")
    prefixes = ["/".join(parts[:i]) for i in range(1, len(parts) + 1)]
    state = False
    for negate, rx in rules:
        if any(rx.fullmatch(p) for p in prefixes):
            state = not negate
    return state


def test_dockerignore_keeps_what_the_build_needs_and_nothing_else():
    rules = dockerignore()
    members = tomllib.loads((REPO / "Cargo.toml").read_text())["workspace"]["members"]
    needed = ["Cargo.toml", "Cargo.lock"]
    for member in members:
        for f in (REPO / member).rglob("*"):
            rel = f.relative_to(REPO).as_posix()
            if f.is_file() and "/target/" not in rel and "__pycache__" not in rel:
                needed.append(rel)
    # Files the crates embed from outside their directory.
    for src in [f for member in members for f in (REPO / member).rglob("*.rs")]:
        for inc in re.findall(r'include_(?:str|bytes)!\(\s*"([^"]+)"\s*\)', src.read_text()):
            needed.append((src.parent / inc).resolve().relative_to(REPO).as_posix())
    needed += [f.relative_to(REPO).as_posix() for f in MODELS.rglob("*") if f.is_file()]
    # Every COPY from the context.
    _, stages = containerfile()
    for stage in stages:
        for rest in stage.all("COPY"):
            words = [w for w in rest.split() if not w.startswith("--")]
            if rest.startswith("--from"):
                continue
            for src in words[:-1]:
                if src != ".":
                    assert (REPO / src).exists(), f"COPY {src}: not in the repository"
                    needed.append(src)
    assert "deploy/zenoh/exogate.json5" in needed
    left_out = [p for p in needed if ignored(p, rules)]
    assert not left_out, f"the build needs these, the ignore file drops them: {left_out[:10]}"
    for p in ["target/release/exogate", ".venv/bin/python", ".git/HEAD", "data/index.json",
              "models/.cache/x", "tests/output/x", "server/gate/target/x", "clients/python/build/x",
              "models/exogate_train/__pycache__/x.pyc", "deploy/compose/admin-token",
              "deploy/compose/secrets/admin-token", "deploy/compose/secrets/server.key",
              "deploy/compose/secrets/ca.key", "deploy/compose/secrets/devices/exo-001.key"]:
        assert ignored(p, rules), f"{p} would be sent to the build"


class _Live(http.server.BaseHTTPRequestHandler):
    status = 200

    def do_GET(self):  # noqa: N802
        code = self.status if self.path == "/live" else 404
        self.send_response(code)
        self.send_header("content-length", "0")
        self.end_headers()

    def log_message(self, *args):
        pass


def _run_healthcheck(http_addr: str, **extra) -> int:
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "EXOGATE_HTTP_ADDR": http_addr, **extra}
    return subprocess.run(["/bin/sh", "-c", healthcheck_command()], env=env, timeout=20).returncode


@pytest.mark.skipif(not shutil.which("bash"), reason="the HEALTHCHECK uses bash")
def test_healthcheck_command_reports_live_and_dead():
    for status, healthy in ((200, True), (503, False)):
        handler = type("H", (_Live,), {"status": status})
        srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        t = threading.Thread(target=srv.serve_forever, daemon=True)
        t.start()
        try:
            addr = f"0.0.0.0:{srv.server_address[1]}"  # the image's form: the port is what counts
            assert (_run_healthcheck(addr) == 0) is healthy, status
        finally:
            srv.shutdown()
            srv.server_close()
    # Nothing listening: unhealthy (with TLS configured too).
    with socket_closed_port() as port:
        assert _run_healthcheck(f"0.0.0.0:{port}") != 0
        assert _run_healthcheck(f"0.0.0.0:{port}", EXOGATE_TLS_CERT="/x.crt") != 0


class socket_closed_port:
    """A loopback port nobody listens on (bound, then closed)."""

    def __enter__(self) -> int:
        import socket

        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        self.port = s.getsockname()[1]
        s.close()
        return self.port

    def __exit__(self, *exc):
        return False


# ------------------------------------------------------------------------------------------------
# Compose


def compose() -> dict:
    return yaml.safe_load((COMPOSE / "compose.yaml").read_text())


def bind_mounts(service: dict) -> dict[str, tuple[Path, str]]:
    """container path -> (host path, mode) of the bind mounts (named volumes left out)."""
    out = {}
    for v in service.get("volumes", []):
        assert isinstance(v, str), "volumes in short syntax"
        parts = v.split(":")
        if parts[0].startswith((".", "/")):
            out[parts[1]] = ((COMPOSE / parts[0]).resolve(), parts[2] if len(parts) > 2 else "rw")
    return out


def compose_default(value: str) -> str:
    """${NAME:-default} -> default."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", value)


def git_ignored(path: Path) -> bool:
    """Whether git ignores `path` (git check-ignore; without git or a checkout, the .gitignore
    next to it, by name or by its first directory)."""
    git = shutil.which("git")
    if git and (REPO / ".git").exists():
        r = subprocess.run([git, "-C", str(REPO), "check-ignore", "-q", "--no-index", str(path)],
                           capture_output=True, timeout=30)
        assert r.returncode in (0, 1), r.stderr
        return r.returncode == 0
    rel = path.resolve().relative_to(COMPOSE)
    rules = (COMPOSE / ".gitignore").read_text().split()
    return rel.name in rules or f"{rel.parts[0]}/" in rules


def _rooted(text: str, root: Path, prefixes: list[str]) -> str:
    """`text` with the absolute container paths under `prefixes` moved under `root`."""
    for prefix in prefixes:
        text = text.replace(prefix, f"{root}{prefix}")
    return text


def _promtool_check(promtool: str, cfg: Path) -> None:
    r = subprocess.run([promtool, "check", "config", str(cfg)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "SUCCESS" in r.stdout + r.stderr and "rules found" in r.stdout + r.stderr


def test_compose_file_wires_the_four_services():
    c = compose()
    services = c["services"]
    assert {"exogate", "zenohd", "prometheus", "grafana"} <= set(services)
    names = known_env()

    for name, svc in services.items():
        for dst, (src, mode) in bind_mounts(svc).items():
            assert src.exists(), f"{name}: {src} does not exist"
            assert mode == "ro", f"{name}: {dst} should be mounted read-only"
        for p in svc.get("ports", []):
            host = compose_default(str(p)).rsplit(":", 2)
            assert len(host) == 3 and host[0] == "127.0.0.1", f"{name}: publish on loopback by default: {p}"
        for dep in svc.get("depends_on", []):
            assert dep in services

    # exogate: built from the Containerfile, a Zenoh client of zenohd, the token as a secret.
    ex = services["exogate"]
    ctx = (COMPOSE / ex["build"]["context"]).resolve()
    assert ctx == REPO and (ctx / ex["build"]["dockerfile"]).resolve() == CONTAINERFILE
    env = {k: str(v) for k, v in ex["environment"].items()}
    assert not set(env) - names, set(env) - names
    _, stages = containerfile()
    effective = {**image_env(stages[-1]), **env}
    mounts = bind_mounts(ex)
    zsrc, _ = mounts[effective["EXOGATE_ZENOH_CONFIG"]]
    zc = json5_load(zsrc.read_text())
    assert zc["mode"] == "client" and zc["scouting"]["multicast"]["enabled"] is False
    router_mounts = bind_mounts(services["zenohd"])
    cmd = services["zenohd"]["command"]
    router_src, _ = router_mounts[cmd[cmd.index("-c") + 1]]
    assert router_src == (DEPLOY / "zenoh" / "router.json5").resolve()
    router = json5_load(router_src.read_text())
    router_port = {port_of(e) for e in router["listen"]["endpoints"]}
    assert zc["connect"]["endpoints"] == [f"tcp/zenohd:{p}" for p in router_port]
    secret = ex["secrets"][0]
    assert effective["EXOGATE_ADMIN_TOKEN_FILE"] == f"/run/secrets/{secret}"
    assert git_ignored(COMPOSE / c["secrets"][secret]["file"])
    http_port = port_of(effective["EXOGATE_HTTP_ADDR"])
    assert any(compose_default(p).endswith(f":{http_port}:{http_port}") for p in ex["ports"])

    # The Zenoh router speaks the protocol of the zenoh crate exogate links (same major version).
    lock = (REPO / "Cargo.lock").read_text()
    crate = re.search(r'name = "zenoh"\nversion = "([^"]+)"', lock).group(1)
    image = compose_default(services["zenohd"]["image"])
    assert image.split(":")[-1].split(".")[0] == crate.split(".")[0], (image, crate)

    # Prometheus scrapes the exogate service, with the shipped rules next to its config.
    prom = services["prometheus"]
    cfg_path = [a.split("=", 1)[1] for a in prom["command"] if a.startswith("--config.file=")][0]
    pmounts = bind_mounts(prom)
    cfg_src, _ = pmounts[cfg_path]
    cfg = yaml.safe_load(cfg_src.read_text())
    targets = [t for sc in cfg["scrape_configs"] for st in sc["static_configs"] for t in st["targets"]]
    assert f"exogate:{http_port}" in targets
    labels = [st.get("labels", {}) for sc in cfg["scrape_configs"] for st in sc["static_configs"]]
    assert {"server_id": effective["EXOGATE_SERVER_ID"]} in labels
    for rule in cfg["rule_files"]:
        src, _ = pmounts[str(Path(cfg_path).parent / rule)]
        assert src == (DEPLOY / "prometheus" / rule).resolve()

    # Grafana: the shipped dashboard provisioning; the datasource points at the prometheus service.
    gmounts = bind_mounts(services["grafana"])
    by_src = {src: dst for dst, (src, _) in gmounts.items()}
    provider_src = (DEPLOY / "grafana" / "provisioning" / "dashboards" / "exogate.yml").resolve()
    assert by_src[provider_src].startswith("/etc/grafana/provisioning/dashboards/")
    provider = yaml.safe_load(provider_src.read_text())
    dash_dir, _ = gmounts[provider["providers"][0]["options"]["path"]]
    assert (dash_dir / "exogate.json").is_file()
    ds_dst = [d for d in gmounts if d.startswith("/etc/grafana/provisioning/datasources/")]
    assert len(ds_dst) == 1
    ds = yaml.safe_load(gmounts[ds_dst[0]][0].read_text())["datasources"][0]
    shipped = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yml").read_text())
    assert ds["uid"] == shipped["datasources"][0]["uid"] and ds["type"] == "prometheus"
    m = re.fullmatch(r"http://([a-z0-9-]+):(\d+)", ds["url"])
    assert m and m.group(1) == "prometheus" and m.group(2) == "9090"


def test_compose_prometheus_config_passes_promtool(tmp_path):
    promtool = shutil.which("promtool")
    need(promtool is not None, "promtool not installed")
    c = compose()
    prom = c["services"]["prometheus"]
    # The container's /etc/prometheus, rebuilt from the compose mounts, and its /run/secrets
    # (placeholder files: promtool checks that the credentials file exists).
    for dst, (src, _) in bind_mounts(prom).items():
        target = tmp_path / dst.lstrip("/")
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src, target)
    for name in prom.get("secrets", []):
        target = tmp_path / "run" / "secrets" / name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text("placeholder\n")
    cfg_path = [a.split("=", 1)[1] for a in prom["command"] if a.startswith("--config.file=")][0]
    cfg = tmp_path / cfg_path.lstrip("/")
    cfg.write_text(_rooted(cfg.read_text(), tmp_path, ["/etc/prometheus/", "/run/secrets/"]))
    _promtool_check(promtool, cfg)
    # The token file is really looked for: without it promtool fails.
    for name in prom.get("secrets", []):
        (tmp_path / "run" / "secrets" / name).unlink()
    r = subprocess.run([promtool, "check", "config", str(cfg)], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0, "promtool did not look for the scrape's credentials file"


def test_zenoh_configs_parse():
    for f in [*(DEPLOY / "zenoh").glob("*.json5"), *COMPOSE.glob("*.json5"), *CONTAINER.glob("*.json5")]:
        cfg = json5_load(f.read_text())
        assert cfg["mode"] in {"peer", "client", "router"}, f
        assert cfg["scouting"]["multicast"]["enabled"] is False, f


# ------------------------------------------------------------------------------------------------
# Kubernetes


# The server's workload: a StatefulSet of N boxes (a multi-box fleet, docs/DEPLOY.md).
WORKLOAD = ("StatefulSet", "exogate")


def k8s_docs() -> dict[str, list[dict]]:
    out = {}
    for f in sorted(K8S.glob("*.yaml")):
        docs = [d for d in yaml.safe_load_all(f.read_text()) if d is not None]
        assert docs, f
        out[f.name] = docs
    return out


def k8s_objects() -> dict[tuple[str, str], dict]:
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    objs = {}
    for name in kust["resources"]:
        for d in yaml.safe_load_all((K8S / name).read_text()):
            objs[(d["kind"], d["metadata"]["name"])] = d
    return objs


def test_k8s_manifests_parse_and_are_all_listed():
    docs = k8s_docs()
    kust = docs.pop("kustomization.yaml")[0]
    assert kust["kind"] == "Kustomization"
    for name, ds in docs.items():
        for d in ds:
            assert d.get("apiVersion") and d.get("kind") and d.get("metadata", {}).get("name"), name
    listed = set(kust["resources"])
    examples = {n for n in docs if n.endswith(".example.yaml")}
    assert listed == set(docs) - examples, "kustomization.yaml must list every manifest"
    assert not any(d["kind"] == "Secret" for n in listed for d in docs[n]), "no token in the repository"
    kinds = {d["kind"] for n in listed for d in docs[n]}
    assert {"Namespace", "StatefulSet", "Service", "ConfigMap", "PodDisruptionBudget"} <= kinds
    ns = [d["metadata"]["name"] for n in listed for d in docs[n] if d["kind"] == "Namespace"]
    assert ns == [kust["namespace"]]


def _container(pod: dict, name: str) -> dict:
    return [c for c in pod["containers"] if c["name"] == name][0]


def example_secrets() -> dict[str, dict]:
    """The Secrets of secret.example.yaml by name."""
    docs = [d for d in yaml.safe_load_all((K8S / "secret.example.yaml").read_text()) if d]
    assert all(d["kind"] == "Secret" for d in docs)
    return {d["metadata"]["name"]: d for d in docs}


def test_k8s_deployment():
    objs = k8s_objects()
    dep = objs[WORKLOAD]
    pod = dep["spec"]["template"]["spec"]
    c = _container(pod, "exogate")
    env = {e["name"]: e.get("value") for e in c["env"]}
    assert not set(env) - known_env(), set(env) - known_env()
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports["grpc"] == port_of(env["EXOGATE_GRPC_ADDR"]) == 50051
    assert ports["http"] == port_of(env["EXOGATE_HTTP_ADDR"]) == 8080
    assert env["EXOGATE_GRPC_ADDR"].startswith("0.0.0.0:") and env["EXOGATE_HTTP_ADDR"].startswith("0.0.0.0:")

    def probe_port(probe):
        p = probe["httpGet"]["port"]
        return ports[p] if isinstance(p, str) else p

    assert c["readinessProbe"]["httpGet"]["path"] == "/ready" and probe_port(c["readinessProbe"]) == 8080
    assert c["livenessProbe"]["httpGet"]["path"] == "/live" and probe_port(c["livenessProbe"]) == 8080
    for kind in ("requests", "limits"):
        assert {"cpu", "memory"} <= set(c["resources"][kind]), kind

    # Security: non-root (the image's uid), read-only root, no privilege, the restricted profile.
    psc = pod["securityContext"]
    assert psc["runAsNonRoot"] is True and psc["runAsUser"] == image_uid()
    assert psc["seccompProfile"]["type"] == "RuntimeDefault"
    for cont in [*pod["containers"], *pod.get("initContainers", [])]:
        sc = cont["securityContext"]
        assert sc["readOnlyRootFilesystem"] is True, cont["name"]
        assert sc["allowPrivilegeEscalation"] is False, cont["name"]
        assert sc["capabilities"]["drop"] == ["ALL"], cont["name"]
        assert sc.get("runAsNonRoot", True) is True and sc.get("privileged", False) is False

    # Volumes: the model repository read-only where EXOGATE_REPOSITORY says; every other mount
    # but /tmp read-only; routing and token files where the variables point.
    volumes = {v["name"]: v for v in pod["volumes"]}
    mounts = {m["mountPath"]: m for m in c["volumeMounts"]}
    for m in mounts.values():
        assert m["name"] in volumes
        assert m.get("readOnly") is True or m["mountPath"] == "/tmp", m
    assert mounts[env["EXOGATE_REPOSITORY"]].get("readOnly") is True

    routing = Path(env["EXOGATE_ROUTING"])
    cm_vol = volumes[mounts[str(routing.parent)]["name"]]["configMap"]["name"]
    assert "subPath" not in mounts[str(routing.parent)], "a subPath mount never sees ConfigMap updates"
    assert routing.name in objs[("ConfigMap", cm_vol)]["data"]

    token = Path(env["EXOGATE_ADMIN_TOKEN_FILE"])
    secret_vol = volumes[mounts[str(token.parent)]["name"]]["secret"]
    examples = example_secrets()
    assert token.name in examples[secret_vol["secretName"]]["stringData"]
    namespace = yaml.safe_load((K8S / "kustomization.yaml").read_text())["namespace"]
    assert {s["metadata"]["namespace"] for s in examples.values()} == {namespace}

    # The model volume gets the image's models before the server starts.
    init = pod["initContainers"][0]
    assert init["image"] == c["image"]
    seeded = [m for m in init["volumeMounts"] if m["name"] == mounts[env["EXOGATE_REPOSITORY"]]["name"]]
    assert seeded and seeded[0]["mountPath"] in " ".join(init["command"])
    assert dep["spec"]["selector"]["matchLabels"].items() <= dep["spec"]["template"]["metadata"]["labels"].items()


def test_k8s_service():
    objs = k8s_objects()
    svc = objs[("Service", "exogate")]
    pod = objs[WORKLOAD]["spec"]["template"]
    c = _container(pod["spec"], "exogate")
    cports = {p["name"]: p["containerPort"] for p in c["ports"]}
    ports = {p["name"]: p for p in svc["spec"]["ports"]}
    assert ports["grpc"]["port"] == 50051 and ports["http"]["port"] == 8080
    for name, p in ports.items():
        target = p.get("targetPort", p["port"])
        assert (cports[target] if isinstance(target, str) else target) == p["port"], name
    assert svc["spec"]["selector"].items() <= pod["metadata"]["labels"].items()


ROUTING_KEYS = {
    "top": {"groups", "models"},
    "group": {"primaries", "shadows"},
    "arm": {"model", "version", "weight"},
    "shadow": {"model", "version", "hop"},
    "model": {"versions", "default"},
}


def check_routing(cfg: dict, bundles: dict[str, list[int]]) -> None:
    """The routing file's schema (server/core/src/routing.rs: deny_unknown_fields)."""
    assert set(cfg) <= ROUTING_KEYS["top"], set(cfg)
    assert cfg.get("groups"), "the example should name a group"
    for gname, g in cfg["groups"].items():
        assert set(g) <= ROUTING_KEYS["group"] and g["primaries"], gname
        for arm in g["primaries"]:
            assert set(arm) <= ROUTING_KEYS["arm"] and arm["model"] in bundles, arm
            assert isinstance(arm.get("weight", 1), int) and arm.get("weight", 1) > 0, arm
        for sh in g.get("shadows", []):
            assert set(sh) <= ROUTING_KEYS["shadow"] and sh["model"] in bundles, sh
            assert isinstance(sh.get("hop", 0), int) and sh.get("hop", 0) >= 0, sh
        for entry in [*g["primaries"], *g.get("shadows", [])]:
            v = entry.get("version", 0)
            assert v == 0 or v in bundles[entry["model"]], entry
    for mname, policy in cfg.get("models", {}).items():
        assert mname in bundles and set(policy) <= ROUTING_KEYS["model"], mname
        versions = policy.get("versions", "all")
        if isinstance(versions, dict):
            assert set(versions) == {"latest"} and isinstance(versions["latest"], int) and versions["latest"] > 0
        elif isinstance(versions, list):
            assert versions and all(isinstance(v, int) and v > 0 for v in versions)
        else:
            assert versions == "all"
        assert isinstance(policy.get("default", 1), int)


def test_k8s_configmap_routing_toml():
    cm = k8s_objects()[("ConfigMap", "exogate-routing")]
    cfg = tomllib.loads(cm["data"]["routing.toml"])
    check_routing(cfg, repository_bundles())
    with pytest.raises(AssertionError):  # the check does reject a wrong file
        check_routing({"groups": {"g": {"primaries": [{"model": "no-such-model"}]}}}, repository_bundles())


def test_routing_check_accepts_the_shipped_routing_file():
    # The schema above against the project's own example (deploy/routing/default.toml).
    shipped = REPO / "deploy" / "routing" / "default.toml"
    check_routing(tomllib.loads(shipped.read_text()), repository_bundles())


def test_k8s_kustomize_build():
    kubectl = shutil.which("kubectl")
    if not kubectl:
        pytest.skip("kubectl not installed")
    r = subprocess.run([kubectl, "kustomize", str(K8S)], capture_output=True, text=True, timeout=60)
    if r.returncode != 0 and "unknown command" in r.stderr:
        pytest.skip("kubectl without kustomize")
    assert r.returncode == 0, r.stderr
    docs = [d for d in yaml.safe_load_all(r.stdout) if d]
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    for d in docs:
        if d["kind"] != "Namespace":
            assert d["metadata"]["namespace"] == kust["namespace"], d["kind"]
    dep = [d for d in docs if d["kind"] == WORKLOAD[0]][0]
    image = kust["images"][0]
    want = f"{image['newName']}:{image['newTag']}"
    pod = dep["spec"]["template"]["spec"]
    assert {c["image"] for c in [*pod["containers"], *pod["initContainers"]]} == {want}


# ------------------------------------------------------------------------------------------------
# Secure defaults (docs/DEPLOY.md, "Secure defaults"): compose and Kubernetes serve TLS with mTLS
# for the devices, take the admin token and the TLS files from secret files, protect the reads,
# and compose publishes on 127.0.0.1 only. Each check fails when its default is undone.

TLS_FILE_VARS = ("EXOGATE_TLS_CERT", "EXOGATE_TLS_KEY", "EXOGATE_TLS_CLIENT_CA")
SECRET_FILE_VARS = ("EXOGATE_ADMIN_TOKEN_FILE", *TLS_FILE_VARS)
# An `openssl rand -hex 32` token, or a bearer token written out (not `$(cat ...)` or `<token>`).
TOKEN_LITERAL = re.compile(r"\b[0-9a-fA-F]{32,}\b|\bBearer[ \t]+(?![$<{])[A-Za-z0-9._~+/=-]{16,}")


def serve_settings(args: list[str], env: dict[str, str]) -> dict[str, str]:
    """The server's settings by variable name: `env`, then the `serve` flags in `args` over it
    (a flag wins over its twin; a flag without a value is a boolean set to true)."""
    out = dict(env)
    assert args and args[0] == "serve", args
    i = 1
    while i < len(args):
        arg = args[i]
        assert arg.startswith("--"), f"unexpected argument {arg!r}"
        name, eq, value = arg[2:].partition("=")
        if not eq:
            if i + 1 < len(args) and not args[i + 1].startswith("--"):
                i += 1
                value = args[i]
            else:
                value = "true"
        out["EXOGATE_" + name.upper().replace("-", "_")] = value
        i += 1
    return out


def _flag(var: str) -> str:
    return "--" + var.removeprefix("EXOGATE_").lower().replace("_", "-")


def _k8s_pod() -> tuple[dict, dict, dict]:
    """(the pod template, its spec, the exogate container)."""
    template = k8s_objects()[WORKLOAD]["spec"]["template"]
    return template, template["spec"], _container(template["spec"], "exogate")


def _k8s_settings(c: dict) -> dict[str, str]:
    assert "command" not in c, "the image's entrypoint runs the server"
    env = {e["name"]: e["value"] for e in c.get("env", []) if "value" in e}
    return serve_settings(c.get("args", ["serve"]), env)


def test_k8s_serves_tls_mtls_and_protected_reads():
    template, pod, c = _k8s_pod()
    settings = _k8s_settings(c)
    assert settings.get("EXOGATE_PROTECT_READ", "").lower() == "true", "EXOGATE_PROTECT_READ is not on"
    for var in SECRET_FILE_VARS:
        assert settings.get(var), f"{var} ({_flag(var)}) is not set"
    assert not set(settings) & {"EXOGATE_ADMIN_TOKEN"}, "the token itself in the environment"
    # The probes follow the HTTP port into TLS (plain HTTP probes keep the pod unready forever)
    # and only ask what protect-read leaves open.
    for probe in ("readinessProbe", "livenessProbe"):
        get = c[probe]["httpGet"]
        assert get.get("scheme") == "HTTPS", f"{probe}: scheme {get.get('scheme', 'HTTP')}"
        assert get["path"] in ("/live", "/ready"), probe
    assert template["metadata"]["annotations"].get("prometheus.io/scheme") == "https"


def test_k8s_token_and_tls_come_from_read_only_secret_volumes():
    _, pod, c = _k8s_pod()
    settings = _k8s_settings(c)
    volumes = {v["name"]: v for v in pod["volumes"]}
    mounts = {m["mountPath"]: m for m in c["volumeMounts"]}
    examples = example_secrets()
    secret_of = {}
    for var in SECRET_FILE_VARS:
        f = Path(settings[var])
        m = mounts.get(str(f.parent))
        assert m, f"{var}={f}: its directory is not a volume mount"
        assert m.get("readOnly") is True, f"{var}: {m['mountPath']} is not mounted readOnly"
        assert "subPath" not in m, f"{var}: a subPath mount never sees a rotated Secret"
        vol = volumes[m["name"]]
        assert set(vol) == {"name", "secret"}, f"{var}: volume {m['name']} is not a Secret volume"
        s = vol["secret"]
        assert s.get("optional", False) is False, f"{var}: an optional Secret lets the pod start without it"
        assert not s.get("items"), f"{var}: the Secret's keys are the file names"
        assert s.get("defaultMode", 0o644) & 0o007 == 0 or var == "EXOGATE_TLS_CLIENT_CA", (
            f"{var}: readable by others in the pod (defaultMode {oct(s.get('defaultMode', 0o644))})")
        assert s["secretName"] in examples, f"{var}: Secret {s['secretName']} not in secret.example.yaml"
        assert f.name in examples[s["secretName"]]["stringData"], f"{var}: no key {f.name}"
        secret_of[var] = s["secretName"]
    # The server certificate and key: one kubernetes.io/tls Secret (kubectl create secret tls).
    tls = examples[secret_of["EXOGATE_TLS_CERT"]]
    assert secret_of["EXOGATE_TLS_KEY"] == secret_of["EXOGATE_TLS_CERT"] and tls["type"] == "kubernetes.io/tls"
    assert (Path(settings["EXOGATE_TLS_CERT"]).name, Path(settings["EXOGATE_TLS_KEY"]).name) == ("tls.crt", "tls.key")
    assert secret_of["EXOGATE_ADMIN_TOKEN_FILE"] != secret_of["EXOGATE_TLS_CERT"]
    # No Secret reaches the container as a variable.
    for e in c.get("env", []):
        assert "secretKeyRef" not in e.get("valueFrom", {}), f"{e['name']}: a Secret as a variable"
    assert not c.get("envFrom"), "envFrom puts whole ConfigMaps / Secrets in the environment"
    # Only what the Service serves takes connections (the Zenoh peer's 7447 stays closed).
    objs = k8s_objects()
    policies = [o for (kind, _), o in objs.items() if kind == "NetworkPolicy"]
    assert len(policies) == 1
    np = policies[0]["spec"]
    assert np["podSelector"]["matchLabels"].items() <= pod_labels().items() and np["policyTypes"] == ["Ingress"]
    allowed = {p["port"] for rule in np["ingress"] for p in rule["ports"]}
    assert allowed == {p["targetPort"] for p in objs[("Service", "exogate")]["spec"]["ports"]}


def pod_labels() -> dict:
    return k8s_objects()[WORKLOAD]["spec"]["template"]["metadata"]["labels"]


def _env_entries(doc) -> list[tuple[str, object]]:
    """Every (name, value) of a Kubernetes `env:` list or a compose `environment:` anywhere."""
    out = []
    if isinstance(doc, dict):
        for key, value in doc.items():
            if key == "env" and isinstance(value, list):
                out += [(e["name"], e.get("value", e.get("valueFrom"))) for e in value if isinstance(e, dict)]
            elif key == "environment" and isinstance(value, dict):
                out += list(value.items())
            elif key == "environment" and isinstance(value, list):
                out += [tuple(str(v).partition("=")[::2]) for v in value]
            else:
                out += _env_entries(value)
    elif isinstance(doc, list):
        for item in doc:
            out += _env_entries(item)
    return out


def test_no_admin_token_literal_in_manifests_or_compose():
    files = [*sorted(K8S.glob("*.yaml")), *sorted(COMPOSE.glob("*.y*ml")), *sorted((DEPLOY / "prometheus").glob("*.yml"))]
    assert K8S / "statefulset.yaml" in files and COMPOSE / "compose.yaml" in files
    for f in files:
        text = f.read_text()
        m = TOKEN_LITERAL.search(text)
        assert not m, f"{f.name}: looks like a token: {m.group(0)[:10]}..."
        for doc in yaml.safe_load_all(text):
            for name, value in _env_entries(doc):
                assert name != "EXOGATE_ADMIN_TOKEN", f"{f.name}: the admin token as a variable"
                if isinstance(value, dict):
                    assert "secretKeyRef" not in value, f"{f.name}: {name} from a Secret as a variable"
                if "TOKEN" in name:  # EXOGATE_ADMIN_TOKEN_FILE, EXOGATE_DEVICE_TOKENS: file paths only
                    assert isinstance(value, str) and value.startswith("/"), f"{f.name}: {name}={value!r}"
            if isinstance(doc, dict) and doc.get("kind") == "ConfigMap":
                for key, value in {**doc.get("data", {}), **doc.get("binaryData", {})}.items():
                    assert "token" not in key.lower() and "token" not in str(value).lower(), (
                        f"{f.name}: a token in ConfigMap {doc['metadata']['name']}")
            for sc in (doc.get("scrape_configs") or []) if isinstance(doc, dict) else []:
                assert "bearer_token" not in sc and "basic_auth" not in sc, f"{f.name}: {sc['job_name']}"
                auth = sc.get("authorization")
                if auth is not None:
                    assert "credentials" not in auth and auth.get("credentials_file"), (
                        f"{f.name}: {sc['job_name']}: the token inline instead of credentials_file")
    # The example Secrets hold placeholders only; compose secrets are files (not environment).
    for name, s in example_secrets().items():
        assert "data" not in s, f"{name}: data in the example"
        for key, value in s["stringData"].items():
            assert value.startswith("REPLACE-"), f"secret.example.yaml {name}/{key} is not a placeholder"
    for name, spec in compose()["secrets"].items():
        assert set(spec) == {"file"}, f"compose secret {name}: {spec}"


def _compose_settings(svc: dict) -> dict[str, str]:
    _, stages = containerfile()
    env = {**image_env(stages[-1]), **{k: str(v) for k, v in (svc.get("environment") or {}).items()}}
    command = svc.get("command", ["serve"])
    return serve_settings(shlex.split(command) if isinstance(command, str) else command, env)


def test_compose_serves_tls_mtls_and_protected_reads_from_secret_files():
    c = compose()
    ex = c["services"]["exogate"]
    settings = _compose_settings(ex)
    assert settings.get("EXOGATE_PROTECT_READ", "").lower() == "true", "EXOGATE_PROTECT_READ is not on"
    rules = dockerignore()
    for var in SECRET_FILE_VARS:
        path = settings.get(var)
        assert path, f"{var} ({_flag(var)}) is not set"
        m = re.fullmatch(r"/run/secrets/([A-Za-z0-9_.-]+)", path)
        assert m, f"{var}={path}: not a compose secret"
        assert m.group(1) in ex["secrets"], f"{var}: secret {m.group(1)} not given to the service"
        src = COMPOSE / c["secrets"][m.group(1)]["file"]
        assert git_ignored(src), f"{src} is not git-ignored"
        assert ignored(src.resolve().relative_to(REPO).as_posix(), rules), f"{src} would go into a build"
    # The secrets directory is not also bind-mounted somewhere.
    for name, svc in c["services"].items():
        for dst, (src, _) in bind_mounts(svc).items():
            assert not git_ignored(src), f"{name}: {dst} mounts an ignored (secret) file"
    # The image's HEALTHCHECK knows about TLS only through the variable.
    assert ex.get("environment", {}).get("EXOGATE_TLS_CERT"), "set TLS through variables (HEALTHCHECK)"


def _published_host_ips(svc: dict) -> list[tuple[object, str]]:
    out = []
    for p in svc.get("ports", []):
        if isinstance(p, dict):
            out.append((p, compose_default(str(p.get("host_ip", "")))))
        else:
            parts = compose_default(str(p)).rsplit(":", 2)
            out.append((p, parts[0] if len(parts) == 3 else ""))
    return out


def test_compose_publishes_ports_on_loopback_only():
    services = compose()["services"]
    published = 0
    for name, svc in services.items():
        assert svc.get("network_mode") != "host", f"{name}: host networking publishes everything"
        for p, host_ip in _published_host_ips(svc):
            published += 1
            assert host_ip == "127.0.0.1", f"{name}: {p} is published on every interface by default"
    assert published >= 5
    assert {str(p) for p in services["exogate"]["ports"]} == {
        "${EXOGATE_PUBLISH_ADDR:-127.0.0.1}:50051:50051", "${EXOGATE_PUBLISH_ADDR:-127.0.0.1}:8080:8080"}


def _compose_header() -> list[str]:
    """The comment block at the top of compose.yaml, one line each, without `#` and indentation."""
    out = []
    for raw in (COMPOSE / "compose.yaml").read_text().splitlines():
        if not raw.startswith("#"):
            break
        out.append(raw[1:].strip())
    return out


def _header_commands(first: str, last: str) -> str:
    """The header's commands from the line starting with `first` to the one containing `last`."""
    lines = _compose_header()
    start = [i for i, line in enumerate(lines) if line.startswith(first)]
    assert len(start) == 1, f"{first!r} in compose.yaml's header: {len(start)} times"
    out = []
    for line in lines[start[0]:]:
        out.append(line)
        if last in line:
            return "\n".join(out) + "\n"
    raise AssertionError(f"no end {last!r} after {first!r}")


def _self_signed_command() -> str:
    """The header's self-signed server certificate (no PKI): the second `openssl req -x509`
    (the first makes the lab CA), with its continuation lines."""
    lines = _compose_header()
    firsts = [i for i, line in enumerate(lines) if line.startswith("openssl req -x509")]
    assert len(firsts) == 2, firsts
    block = []
    for line in lines[firsts[1]:]:
        block.append(line)
        if not line.endswith("\\"):
            break
    return "\n".join(block) + "\n"


def _openssl_text(openssl: str, cert: Path) -> str:
    return subprocess.run([openssl, "x509", "-in", str(cert), "-noout", "-text"], capture_output=True,
                          text=True, check=True, timeout=30).stdout


@pytest.fixture(scope="module")
def lab_pki(tmp_path_factory) -> Path:
    """compose.yaml's lab PKI commands, run as written in a scratch directory: its secrets/."""
    openssl, bash = shutil.which("openssl"), shutil.which("bash")
    need(openssl is not None and bash is not None, "openssl and bash are needed")
    d = tmp_path_factory.mktemp("compose")
    script = _header_commands("mkdir -m 0700 secrets", "chmod ")
    r = subprocess.run([bash, "-euo", "pipefail", "-c", script], cwd=d, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"the lab PKI commands fail:\n{script}\n{r.stderr[-2000:]}"
    return d / "secrets"


def test_compose_lab_pki_commands_make_what_the_stack_mounts(lab_pki):
    openssl = shutil.which("openssl")
    assert lab_pki.stat().st_mode & 0o077 == 0, "the secrets directory must be private (0700)"
    c = compose()
    for name, spec in c["secrets"].items():
        made = lab_pki.parent / spec["file"]
        assert made.is_file(), f"compose secret {name}: the commands do not make {spec['file']}"
    token = (lab_pki / "admin-token").read_text().strip()
    assert re.fullmatch(r"[0-9a-f]{64}", token)
    # Readable by the containers' users (uid 10001, Prometheus' 65534) through the bind mount.
    for name in ("admin-token", "server.key", "server.crt", "ca.crt"):
        assert (lab_pki / name).stat().st_mode & 0o004, f"{name} is not readable in the containers"

    def verify(purpose, cert):
        r = subprocess.run([openssl, "verify", "-CAfile", str(lab_pki / "ca.crt"), "-purpose", purpose, str(cert)],
                           capture_output=True, text=True, timeout=30)
        assert r.returncode == 0 and ": OK" in r.stdout, r.stdout + r.stderr

    verify("sslserver", lab_pki / "server.crt")
    server = _openssl_text(openssl, lab_pki / "server.crt")
    # The names clients check: the compose service (Prometheus' target host), the published address.
    for name in ("DNS:exogate", "IP Address:127.0.0.1"):
        assert name in server, f"the server certificate lacks {name}"
    prom_cfg = yaml.safe_load((COMPOSE / "prometheus.yml").read_text())
    for sc in prom_cfg["scrape_configs"]:
        for st in sc["static_configs"]:
            for target in st["targets"]:
                host = sc.get("tls_config", {}).get("server_name") or target.rsplit(":", 1)[0]
                assert f"DNS:{host}" in server, f"Prometheus checks {host}, the certificate does not name it"
    # One certificate per device in exo-sim fleet's --tls-identity-dir layout; CN and SAN = its id.
    devices = sorted((lab_pki / "devices").glob("*.pem"))
    assert [p.stem for p in devices][:2] == ["exo-001", "exo-002"], devices
    for pem in devices:
        verify("sslclient", pem)
        assert (pem.parent / f"{pem.stem}.key").is_file()
        text = _openssl_text(openssl, pem)
        assert f"CN = {pem.stem}" in text and f"DNS:{pem.stem}" in text, pem.name
    assert not (lab_pki / "ca.key").stat().st_mode & 0o077, "the CA key is readable by others"


def test_compose_self_signed_lab_certificate_can_be_pinned(tmp_path):
    openssl, bash = shutil.which("openssl"), shutil.which("bash")
    need(openssl is not None and bash is not None, "openssl and bash are needed")
    r = subprocess.run([bash, "-euo", "pipefail", "-c", _self_signed_command()], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    text = _openssl_text(openssl, tmp_path / "server.crt")
    # Its own CA file (pinned); CA:FALSE, or the Rust client (webpki) refuses it as a server's own.
    r = subprocess.run([openssl, "verify", "-CAfile", str(tmp_path / "server.crt"), "-purpose", "sslserver",
                        str(tmp_path / "server.crt")], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "CA:FALSE" in text and "DNS:exogate" in text and "IP Address:127.0.0.1" in text
    assert "TLS Web Server Authentication" in text


def _prometheus_job(cfg: dict, job: str = "exogate") -> dict:
    jobs = [sc for sc in cfg["scrape_configs"] if sc["job_name"] == job]
    assert len(jobs) == 1
    return jobs[0]


def test_compose_prometheus_scrapes_with_the_token_over_tls():
    c = compose()
    prom, ex = c["services"]["prometheus"], c["services"]["exogate"]
    cfg_path = [a.split("=", 1)[1] for a in prom["command"] if a.startswith("--config.file=")][0]
    job = _prometheus_job(yaml.safe_load(bind_mounts(prom)[cfg_path][0].read_text()))
    assert job.get("scheme") == "https"
    auth = job.get("authorization") or {}
    assert auth.get("type", "Bearer") == "Bearer" and auth.get("credentials_file")

    def secret_file(svc, path):
        m = re.fullmatch(r"/run/secrets/([A-Za-z0-9_.-]+)", path)
        assert m and m.group(1) in svc.get("secrets", []), f"{path}: not a secret of the service"
        return (COMPOSE / c["secrets"][m.group(1)]["file"]).resolve()

    settings = _compose_settings(ex)
    assert secret_file(prom, auth["credentials_file"]) == secret_file(ex, settings["EXOGATE_ADMIN_TOKEN_FILE"])
    tls = job.get("tls_config") or {}
    assert tls.get("ca_file") and not tls.get("insecure_skip_verify")
    secret_file(prom, tls["ca_file"])


KUBE_PROM = DEPLOY / "prometheus" / "kubernetes.yml"


def test_k8s_prometheus_scrape_config_matches_the_deployment():
    job = _prometheus_job(yaml.safe_load(KUBE_PROM.read_text()))
    template, pod, c = _k8s_pod()
    ann = template["metadata"]["annotations"]
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    svc = k8s_objects()[("Service", "exogate")]["metadata"]["name"]
    assert job["scheme"] == ann["prometheus.io/scheme"] == "https"
    assert job["metrics_path"] == ann["prometheus.io/path"]
    auth = job["authorization"]
    assert auth.get("type", "Bearer") == "Bearer" and auth["credentials_file"] and "credentials" not in auth
    tls = job["tls_config"]
    assert tls["ca_file"] and not tls.get("insecure_skip_verify")
    ns = kust["namespace"]
    # Pods are scraped by IP: the name checked is the Service's, which the certificate must list.
    assert tls["server_name"] in {f"{svc}.{ns}.svc", f"{svc}.{ns}.svc.cluster.local"}
    assert tls["server_name"] in (K8S / "secret.example.yaml").read_text()
    sd = job["kubernetes_sd_configs"]
    assert [s["role"] for s in sd] == ["pod"] and sd[0]["namespaces"]["names"] == [ns]
    keep = {tuple(r["source_labels"]): r["regex"] for r in job["relabel_configs"] if r.get("action") == "keep"}
    assert re.fullmatch(keep[("__meta_kubernetes_pod_annotation_prometheus_io_scrape",)], ann["prometheus.io/scrape"])
    port_names = [p["name"] for p in c["ports"]
                  if re.fullmatch(keep[("__meta_kubernetes_pod_container_port_name",)], p["name"])]
    assert [p["containerPort"] for p in c["ports"] if p["name"] in port_names] == [
        port_of(_k8s_settings(c)["EXOGATE_HTTP_ADDR"])]


def test_k8s_prometheus_config_passes_promtool(tmp_path):
    promtool = shutil.which("promtool")
    need(promtool is not None, "promtool not installed")
    etc = tmp_path / "etc" / "prometheus"
    etc.mkdir(parents=True)
    shutil.copy(DEPLOY / "prometheus" / "rules.yml", etc / "rules.yml")
    text = _rooted(KUBE_PROM.read_text(), tmp_path, ["/etc/prometheus/"])
    cfg = yaml.safe_load(text)
    for sc in cfg["scrape_configs"]:
        for f in (sc["authorization"]["credentials_file"], sc["tls_config"]["ca_file"]):
            Path(f).parent.mkdir(parents=True, exist_ok=True)
            Path(f).write_text("placeholder\n")
    path = etc / "prometheus.yml"
    path.write_text(text)
    r = subprocess.run([promtool, "check", "config", str(path)], capture_output=True, text=True, timeout=60)
    if r.returncode != 0 and "kubernetes_sd_configs not found" in r.stdout + r.stderr:
        # Debian's promtool is built without Kubernetes discovery: check the rest (scheme, token
        # file, TLS, relabelling) with the discovery swapped for a static target.
        for sc in cfg["scrape_configs"]:
            sc.pop("kubernetes_sd_configs")
            sc["static_configs"] = [{"targets": ["10.0.0.1:8080"]}]
        path.write_text(yaml.safe_dump(cfg))
    _promtool_check(promtool, path)


def _grpc():
    try:
        import grpc
    except ImportError:
        return None
    return grpc


def _varint(n: int) -> bytes:
    out = b""
    while True:
        b, n = n & 0x7F, n >> 7
        out += bytes([b | (0x80 if n else 0)])
        if not n:
            return out


def _open_request(device_id: str, model: str, sample_rate_hz: float = 175.0) -> bytes:
    """exogate.v1.StreamRequest{open: Open{device_id, model, sample_rate_hz}}, protobuf wire format."""
    def field(num, data):
        return _varint(num << 3 | 2) + _varint(len(data)) + data
    rate = _varint(5 << 3 | 1) + struct.pack("<d", sample_rate_hz)
    return field(1, field(1, device_id.encode()) + field(2, model.encode()) + rate)


def _grpc_call(grpc, target, creds, name, method, request, streaming=False):
    """One raw call; returns the response bytes or the grpc.StatusCode it failed with."""
    ident = lambda b: b  # noqa: E731
    with grpc.secure_channel(target, creds, options=[("grpc.ssl_target_name_override", name)]) as ch:
        try:
            if streaming:
                call = ch.stream_stream(method, request_serializer=ident, response_deserializer=ident)
                return list(call(iter([request]), timeout=15))
            return ch.unary_unary(method, request_serializer=ident, response_deserializer=ident)(request, timeout=15)
        except grpc.RpcError as e:
            return e.code()


def test_server_with_the_compose_defaults(lab_pki, tmp_path):
    """The server started with compose's settings on the files its header's commands make."""
    import ssl

    grpc = _grpc()
    need(grpc is not None, "grpcio not in the venv")
    c = compose()
    settings = _compose_settings(c["services"]["exogate"])
    args = []
    for var in SECRET_FILE_VARS:
        name = re.fullmatch(r"/run/secrets/(.+)", settings[var]).group(1)
        args += [_flag(var), str(lab_pki.parent / c["secrets"][name]["file"])]
    assert settings["EXOGATE_PROTECT_READ"] == "true"
    args.append("--protect-read")
    ctx = ssl.create_default_context(cafile=str(lab_pki / "ca.crt"))
    server = Server(tmp_path, extra_args=args, ssl_context=ctx)
    try:
        server.wait_ready()
        token = (lab_pki / "admin-token").read_text().strip()
        auth = {"authorization": f"Bearer {token}"}
        # Probes open; reads only with the token.
        assert server.get("/live")[0] == 200
        for path in ("/metrics", "/v1/models", "/"):
            assert server.get(path)[0] == 401, path
            assert server.get(path, auth)[0] == 200, path
        assert server.get("/metrics", {"authorization": "Bearer " + "0" * 64})[0] == 401
        # No plaintext on the HTTP port.
        host, port = server.http.rsplit(":", 1)
        plain = http.client.HTTPConnection(host, int(port), timeout=5)
        try:
            plain.request("GET", "/live")
            assert plain.getresponse().status != 200
        except (http.client.HTTPException, OSError):
            pass
        finally:
            plain.close()
        # gRPC: a device needs its certificate, and may only stream under the id it names.
        ca = (lab_pki / "ca.crt").read_bytes()
        dev = lab_pki / "devices"
        with_cert = grpc.ssl_channel_credentials(ca, (dev / "exo-001.key").read_bytes(),
                                                 (dev / "exo-001.pem").read_bytes())
        health = "/grpc.health.v1.Health/Check"
        assert isinstance(_grpc_call(grpc, server.grpc, with_cert, "exogate", health, b""), bytes)
        assert _grpc_call(grpc, server.grpc, grpc.ssl_channel_credentials(ca), "exogate", health, b"") == \
            grpc.StatusCode.UNAVAILABLE, "a client without a certificate got through"
        stream = "/exogate.v1.Gate/Stream"
        assert _grpc_call(grpc, server.grpc, with_cert, "exogate", stream,
                          _open_request("exo-002", "no-such-model"), streaming=True) == grpc.StatusCode.PERMISSION_DENIED
        # Its own id passes the identity check (and then fails on the model, as it should).
        assert _grpc_call(grpc, server.grpc, with_cert, "exogate", stream,
                          _open_request("exo-001", "no-such-model"), streaming=True) == grpc.StatusCode.NOT_FOUND
    finally:
        server.stop()


def test_server_with_a_pinned_self_signed_certificate(tmp_path):
    """The lab without a PKI: a self-signed server certificate pinned in the clients."""
    import ssl

    grpc = _grpc()
    need(grpc is not None, "grpcio not in the venv")
    need(shutil.which("openssl") is not None and shutil.which("bash") is not None, "openssl and bash are needed")
    pki = tmp_path / "pki"
    pki.mkdir()
    subprocess.run(["bash", "-euo", "pipefail", "-c", _self_signed_command()], cwd=pki, check=True,
                   capture_output=True, timeout=60)
    ctx = ssl.create_default_context(cafile=str(pki / "server.crt"))
    server = Server(tmp_path, extra_args=["--tls-cert", str(pki / "server.crt"), "--tls-key", str(pki / "server.key")],
                    ssl_context=ctx)
    try:
        server.wait_ready()
        assert server.get("/live")[0] == 200
        creds = grpc.ssl_channel_credentials((pki / "server.crt").read_bytes())
        assert isinstance(_grpc_call(grpc, server.grpc, creds, "exogate", "/grpc.health.v1.Health/Check", b""), bytes)
    finally:
        server.stop()


# ------------------------------------------------------------------------------------------------
# The real server under the unit's MemoryDenyWriteExecute= and SystemCallFilter=.

def _server_bin() -> Path:
    if os.environ.get("EXOGATE_BIN"):
        return Path(os.environ["EXOGATE_BIN"])
    release, debug = REPO / "target" / "release" / "exogate", REPO / "target" / "debug" / "exogate"
    return release if release.is_file() or not debug.is_file() else debug


SERVER_BIN = _server_bin()


def _ort_lib() -> Path | None:
    for lib in sorted((REPO / ".venv" / "lib").glob(f"python3*/site-packages/onnxruntime/capi/{dylib_name()}")):
        return lib
    return None


def _elf_mdwe_problems(path: Path) -> list[str]:
    """What would need writable+executable memory when the library is mapped: an executable
    stack (PT_GNU_STACK with PF_X) or text relocations."""
    data = path.read_bytes()
    assert data[:4] == b"\x7fELF" and data[4] == 2 and data[5] == 1, "64-bit little-endian ELF"
    phoff = struct.unpack_from("<Q", data, 0x20)[0]
    phentsize, phnum = struct.unpack_from("<HH", data, 0x36)
    problems, dynamic = [], None
    for i in range(phnum):
        p_type, p_flags, p_offset, _, _, p_filesz = struct.unpack_from("<IIQQQQ", data, phoff + i * phentsize)
        if p_type == 0x6474E551 and p_flags & 1:  # PT_GNU_STACK, PF_X
            problems.append("executable stack")
        if p_type == 2:  # PT_DYNAMIC
            dynamic = (p_offset, p_filesz)
    if dynamic:
        off, size = dynamic
        for j in range(0, size, 16):
            tag, val = struct.unpack_from("<qQ", data, off + j)
            if tag == 0:
                break
            if tag == 22 or (tag == 30 and val & 4):  # DT_TEXTREL, DT_FLAGS & DF_TEXTREL
                problems.append("text relocations")
    return problems


def test_onnxruntime_library_needs_no_writable_executable_memory():
    lib = _ort_lib()
    need(lib is not None, f"no {dylib_name()} in .venv (models/setup-venv.sh)")
    assert _elf_mdwe_problems(lib) == []


# systemd's MemoryDenyWriteExecute= as seccomp rules (src/shared/seccomp-util.c): EPERM for
# mmap with PROT_WRITE|PROT_EXEC, mprotect/pkey_mprotect with PROT_EXEC, shmat with SHM_EXEC.
_ARCH = {
    "x86_64": (0xC000003E, {"mmap": 9, "mprotect": 10, "pkey_mprotect": 329, "shmat": 30}),
    "aarch64": (0xC00000B7, {"mmap": 222, "mprotect": 226, "pkey_mprotect": 288, "shmat": 196}),
}


class _SockFilter(ctypes.Structure):
    _fields_ = [("code", ctypes.c_ushort), ("jt", ctypes.c_ubyte), ("jf", ctypes.c_ubyte), ("k", ctypes.c_uint32)]


class _SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.POINTER(_SockFilter))]


def _mdwe_preexec():
    """A preexec_fn installing NoNewPrivileges and the MemoryDenyWriteExecute filter."""
    arch = platform.machine()
    if arch not in _ARCH or not sys.platform.startswith("linux"):
        pytest.skip(f"no seccomp emulation for {arch}")
    audit_arch, nr = _ARCH[arch]
    LD, JEQ, JSET, AND, RET = 0x20, 0x15, 0x45, 0x54, 0x06
    ALLOW, DENY = 0x7FFF0000, 0x00050000 | 1  # SECCOMP_RET_ALLOW, SECCOMP_RET_ERRNO | EPERM
    prot = 32  # low word of seccomp_data.args[2]
    # (opcode, k, jump-true label, jump-false label)
    prog = [
        ("ld", LD, 4, None, None),
        ("", JEQ, audit_arch, None, "allow"),
        ("", LD, 0, None, None),
        ("", JEQ, nr["mmap"], "mmap", None),
        ("", JEQ, nr["mprotect"], "mprot", None),
        ("", JEQ, nr["pkey_mprotect"], "mprot", None),
        ("", JEQ, nr["shmat"], "shmat", "allow"),
        ("mmap", LD, prot, None, None),
        ("", AND, 0x2 | 0x4, None, None),
        ("", JEQ, 0x2 | 0x4, "deny", "allow"),
        ("mprot", LD, prot, None, None),
        ("", JSET, 0x4, "deny", "allow"),
        ("shmat", LD, prot, None, None),
        ("", JSET, 0o100000, "deny", "allow"),
        ("allow", RET, ALLOW, None, None),
        ("deny", RET, DENY, None, None),
    ]
    labels = {label: i for i, (label, *_rest) in enumerate(prog) if label}
    arr = (_SockFilter * len(prog))()
    for i, (_, code, k, jt, jf) in enumerate(prog):
        arr[i] = _SockFilter(code, labels[jt] - i - 1 if jt else 0, labels[jf] - i - 1 if jf else 0, k)
    fprog = _SockFprog(len(prog), arr)
    libc = ctypes.CDLL(None, use_errno=True)

    def install():
        if libc.prctl(38, 1, 0, 0, 0) != 0:  # PR_SET_NO_NEW_PRIVS
            raise OSError(ctypes.get_errno(), "PR_SET_NO_NEW_PRIVS")
        if libc.prctl(22, 2, ctypes.byref(fprog), 0, 0) != 0:  # PR_SET_SECCOMP, FILTER
            raise OSError(ctypes.get_errno(), "PR_SET_SECCOMP")

    install.keep = (arr, fprog)  # alive until the fork
    return install


def _place(src: Path, dst: Path) -> Path:
    """`src` at `dst`: a hard link where the file system allows, else a copy."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)
    return dst


class Server:
    """`exogate serve` on 127.0.0.1:0 with the bundled models and a loopback Zenoh peer."""

    def __init__(self, workdir: Path, wrapper: list[str] | None = None, preexec=None, stage=False,
                 extra_args: list[str] | None = None, ssl_context=None):
        """`stage`: run from copies in `workdir` (for a server run as another user, who may not
        be able to enter the checkout's directories, e.g. a clone in a mode-700 temp dir).
        `extra_args` go after the serve flags; with `ssl_context`, `get` speaks HTTPS."""
        self.ssl_context = ssl_context
        lib = _ort_lib()
        need(SERVER_BIN.is_file() and lib is not None,
             f"needs {SERVER_BIN} (cargo build -p exogate) and the venv's ONNX Runtime")
        server_bin, models = SERVER_BIN, MODELS
        if stage:
            server_bin, lib = _place(SERVER_BIN, workdir / "exogate"), _place(lib, workdir / lib.name)
            models = Path(shutil.copytree(MODELS, workdir / "repository"))
        zenoh = workdir / "zenoh.json5"
        zenoh.write_text(
            '{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] }, connect: { endpoints: [] },'
            " scouting: { multicast: { enabled: false }, gossip: { enabled: false } } }\n"
        )
        zenoh.chmod(0o644)
        env = {k: v for k, v in os.environ.items() if not k.startswith("EXOGATE_")}
        # ONNX Runtime keeps a device-id file under the cache directory: a scratch one.
        env.update(ORT_DYLIB_PATH=str(lib), HOME=str(workdir), XDG_CACHE_HOME=str(workdir / "cache"),
                   RUST_LOG="warn")
        cmd = [*(wrapper or []), str(server_bin), "serve", "--repository", str(models),
               "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--zenoh-config", str(zenoh),
               *(extra_args or [])]
        self.stderr = open(workdir / "stderr.log", "w+")
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self.stderr, text=True, env=env,
                                     preexec_fn=preexec)
        lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: [lines.put(x) for x in self.proc.stdout], daemon=True).start()
        deadline = time.monotonic() + 60
        self.http = self.grpc = None
        while self.http is None:
            try:
                line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                line = ""
            m = re.search(r"(grpc|http) listening on (\S+)", line)
            if m:
                setattr(self, m.group(1), m.group(2))
            elif time.monotonic() > deadline or self.proc.poll() is not None:
                said = self.log()
                self.stop()
                pytest.fail(f"the server did not start: {said}")

    def get(self, path: str, headers: dict[str, str] | None = None) -> tuple[int, bytes]:
        host, port = self.http.rsplit(":", 1)
        if self.ssl_context is None:
            conn = http.client.HTTPConnection(host, int(port), timeout=5)
        else:
            conn = http.client.HTTPSConnection(host, int(port), timeout=5, context=self.ssl_context)
        try:
            conn.request("GET", path, headers=headers or {})
            r = conn.getresponse()
            return r.status, r.read()
        finally:
            conn.close()

    def wait_ready(self, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.get("/ready")[0] == 200:
                return
            time.sleep(0.1)
        pytest.fail(f"/ready never answered 200: {self.log()}")

    def log(self) -> str:
        self.stderr.flush()
        self.stderr.seek(0)
        return self.stderr.read()[-4000:]

    def stop(self, pid: int | None = None) -> None:
        if self.proc.poll() is None:
            os.kill(pid or self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.stderr.close()


def test_server_serves_under_memory_deny_write_execute(tmp_path):
    preexec = _mdwe_preexec()
    # The filter is in force: a writable+executable mapping is refused, a plain one is not.
    probe = "import mmap; mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE{})"
    r = subprocess.run([sys.executable, "-c", probe.format(" | mmap.PROT_EXEC")], preexec_fn=preexec,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode != 0 and "PermissionError" in r.stderr, r.stderr
    r = subprocess.run([sys.executable, "-c", probe.format("")], preexec_fn=preexec, capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 0, r.stderr

    server = Server(tmp_path, preexec=preexec)
    try:
        status = Path(f"/proc/{server.proc.pid}/status").read_text()
        assert re.search(r"^Seccomp:\s+2$", status, re.M), "the server runs without the filter"
        assert re.search(r"^NoNewPrivs:\s+1$", status, re.M)
        server.wait_ready()
        code, body = server.get("/v1/models")
        assert code == 200
        listing = json.loads(body)
        loaded = {(m["name"], m["version"]) for m in listing["models"]}
        want = {(name, v) for name, vs in repository_bundles().items() for v in vs}
        assert loaded == want and not listing["refused"], listing.get("refused")
        # The image's HEALTHCHECK against the real server.
        if shutil.which("bash"):
            assert _run_healthcheck(f"0.0.0.0:{port_of(server.http)}") == 0
    finally:
        server.stop()


def syscall_groups() -> dict[str, list[str]]:
    out = subprocess.run([_systemd_analyze(), "syscall-filter", "--no-pager"], capture_output=True,
                         text=True, timeout=60).stdout
    groups: dict[str, list[str]] = {}
    current = None
    for line in out.splitlines():
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        if not line[0].isspace():
            current = groups.setdefault(s.split()[0], [])
        elif current is not None:
            current.append(s.split()[0])
    assert "@system-service" in groups
    return groups


def expand(items: list[str], groups: dict[str, list[str]]) -> set[str]:
    out: set[str] = set()
    for item in items:
        out |= expand(groups[item], groups) if item.startswith("@") else {item}
    return out


def test_server_syscalls_stay_inside_the_unit_filter(tmp_path):
    strace = shutil.which("strace")
    need(strace is not None, "strace not installed")
    traced = subprocess.run([strace, "-f", "-qq", "-o", os.devnull, "true"], capture_output=True)
    need(traced.returncode == 0, f"strace cannot trace here: {traced.stderr.decode(errors='replace')}")
    groups = syscall_groups()
    allowed: set[str] = set()
    for value in unit()["Service"]["SystemCallFilter"]:
        if value.startswith("~"):
            allowed -= expand(value[1:].split(), groups)
        else:
            allowed |= expand(value.split(), groups)

    # As an unprivileged user, like the service: as root, SQLite inside ONNX Runtime would also
    # chown its device-id file (the service never runs as root).
    workdir = Path(tempfile.mkdtemp(prefix="exogate-strace-"))
    try:
        summary = workdir / "strace.txt"
        wrapper = [strace, "-f", "-qq", "-c", "-o", str(summary)]
        if os.geteuid() == 0:
            os.chown(workdir, 65534, 65534)
            wrapper += ["-u", "nobody"]
        server = Server(workdir, wrapper=wrapper, stage=True)
        try:
            server.wait_ready()
            assert server.get("/metrics")[0] == 200 and server.get("/v1/models")[0] == 200
            children = Path(f"/proc/{server.proc.pid}/task/{server.proc.pid}/children").read_text().split()
            assert len(children) == 1
        finally:
            server.stop(pid=int(children[0]) if "children" in locals() and children else None)
        used = set()
        for line in summary.read_text().splitlines():
            fields = line.split()
            if fields and re.fullmatch(r"[a-z_0-9]+", fields[-1]) and fields[-1] not in {"total", "syscall"}:
                used.add(fields[-1])
        assert {"mmap", "openat", "socket", "bind"} <= used, used
        outside = sorted(used - allowed)
        assert not outside, f"system calls outside the unit's SystemCallFilter=: {outside}"
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


# ------------------------------------------------------------------------------------------------
# A multi-box fleet (docs/DEPLOY.md, "Multi-box fleet"): N boxes the devices address one by one,
# one Zenoh router, Prometheus on every box, and a check that the boxes serve the same models.

HEADLESS = ("Service", "exogate-headless")
CHECK_MODELS = DEPLOY / "check-fleet-models.py"


def _fleet_names() -> tuple[dict, dict, str, list[str]]:
    """(the StatefulSet, the headless Service, the namespace, every box's DNS name)."""
    objs = k8s_objects()
    sts, svc = objs[WORKLOAD], objs[HEADLESS]
    ns = yaml.safe_load((K8S / "kustomization.yaml").read_text())["namespace"]
    names = [f"{sts['metadata']['name']}-{i}.{svc['metadata']['name']}.{ns}.svc.cluster.local"
             for i in range(sts["spec"]["replicas"])]
    return sts, svc, ns, names


def test_k8s_statefulset_is_a_fleet_of_separately_addressable_boxes():
    objs = k8s_objects()
    sts, svc, ns, names = _fleet_names()
    spec = sts["spec"]
    labels = spec["template"]["metadata"]["labels"]
    assert spec["replicas"] >= 2, "one box is no fleet"
    # Addressable one by one: the pods' stable names under a headless Service that selects them.
    assert spec["serviceName"] == svc["metadata"]["name"]
    assert svc["spec"]["clusterIP"] == "None", "a virtual IP would balance the devices, not address them"
    assert svc["spec"].get("publishNotReadyAddresses", False) is False, "an unready box must have no address"
    assert svc["spec"]["selector"].items() <= labels.items()
    assert spec["selector"]["matchLabels"].items() <= labels.items()
    assert spec.get("podManagementPolicy") == "Parallel"
    c = _container(spec["template"]["spec"], "exogate")
    cports = {p["name"]: p["containerPort"] for p in c["ports"]}
    ports = {p["name"]: p for p in svc["spec"]["ports"]}
    assert ports["grpc"]["port"] == cports[ports["grpc"]["targetPort"]] == 50051
    # The NetworkPolicy lets in what the per-box addresses serve.
    np = [o for (kind, _), o in objs.items() if kind == "NetworkPolicy"][0]["spec"]
    allowed = {p["port"] for rule in np["ingress"] for p in rule["ports"]}
    assert {p["targetPort"] for p in svc["spec"]["ports"]} <= allowed
    # One box per node.
    terms = spec["template"]["spec"]["affinity"]["podAntiAffinity"]["requiredDuringSchedulingIgnoredDuringExecution"]
    assert any(t["topologyKey"] == "kubernetes.io/hostname"
               and t["labelSelector"]["matchLabels"].items() <= labels.items() for t in terms), terms
    # Ready only with models loaded: the probe is the server's /ready (503 until a model is
    # loaded, while draining, or when inference keeps failing: server/exogate/src/http.rs and
    # http_state.rs).
    assert c["readinessProbe"]["httpGet"]["path"] == "/ready"
    http_rs = (REPO / "server" / "exogate" / "src" / "http.rs").read_text()
    state_rs = (REPO / "server" / "exogate" / "src" / "http_state.rs").read_text()
    assert '.route("/ready", get(ready))' in http_rs and "no model loaded" in state_rs
    # Each box is its own server id (Zenoh keys, Prometheus' server_id): the pod name.
    env = {e["name"]: e for e in c["env"]}
    assert env["EXOGATE_SERVER_ID"]["valueFrom"]["fieldRef"]["fieldPath"] == "metadata.name"
    # The same routing and models on every box: one ConfigMap and the image's models, mounted
    # by the one pod template (no per-replica volumeClaimTemplates that could drift).
    assert not spec.get("volumeClaimTemplates")
    pod = spec["template"]["spec"]
    volumes = {v["name"]: v for v in pod["volumes"]}
    mounts = {m["mountPath"]: m for m in c["volumeMounts"]}
    settings = _k8s_settings(c)
    routing_vol = volumes[mounts[str(Path(settings["EXOGATE_ROUTING"]).parent)]["name"]]
    assert routing_vol["configMap"]["name"] in {n for (k, n) in objs if k == "ConfigMap"}
    models_vol = volumes[mounts[settings["EXOGATE_REPOSITORY"]]["name"]]
    seeded = any(i["image"] == c["image"] and any(m["name"] == models_vol["name"] for m in i["volumeMounts"])
                 for i in pod.get("initContainers", []))
    shared = models_vol.get("persistentVolumeClaim") or models_vol.get("nfs")
    assert seeded or shared, "every box must get the same model repository"
    # The server certificate must name the boxes; the docs give the devices those names.
    secrets = (K8S / "secret.example.yaml").read_text()
    assert f"*.{svc['metadata']['name']}.{ns}.svc.cluster.local" in secrets
    docs = (REPO / "docs" / "DEPLOY.md").read_text()
    for name in names:
        assert name in docs, f"docs/DEPLOY.md does not give the devices {name}"


def test_k8s_pod_disruption_budget_takes_one_box_at_a_time():
    objs = k8s_objects()
    sts = objs[WORKLOAD]
    pdbs = [o for (kind, _), o in objs.items() if kind == "PodDisruptionBudget"]
    assert len(pdbs) == 1
    spec = pdbs[0]["spec"]
    assert spec["selector"]["matchLabels"].items() <= sts["spec"]["template"]["metadata"]["labels"].items()
    n = sts["spec"]["replicas"]
    if "maxUnavailable" in spec:
        down = spec["maxUnavailable"]
    else:
        down = n - spec["minAvailable"]
    assert down == 1, f"{down} boxes may be evicted at once of {n}"
    assert sts["spec"]["updateStrategy"]["rollingUpdate"]["maxUnavailable"] == 1


def _tcp_endpoints(eps: list[str]) -> list[tuple[str, int]]:
    out = []
    for e in eps:
        m = re.fullmatch(r"tcp/([0-9.]+|[A-Za-z0-9.-]+):(\d+)", e)
        assert m, f"not an explicit tcp/<host>:<port> endpoint: {e}"
        out.append((m.group(1), int(m.group(2))))
    return out


def test_zenoh_router_fits_a_fleet_every_box_connects_to():
    router = json5_load((DEPLOY / "zenoh" / "router.json5").read_text())
    client = json5_load((DEPLOY / "zenoh" / "exogate-fleet.json5").read_text())
    assert router["mode"] == "router" and client["mode"] == "client"
    for cfg in (router, client):
        assert cfg["scouting"]["multicast"]["enabled"] is False
        assert cfg["scouting"]["gossip"]["enabled"] is False
    [(_, port)] = _tcp_endpoints(router["listen"]["endpoints"])
    # The example box connects to a router on this machine, on the router's port.
    assert _tcp_endpoints(client["connect"]["endpoints"]) == [("127.0.0.1", port)]
    assert "listen" not in client, "a box of the fleet is the router's client, it listens on nothing"


def test_prometheus_scrapes_every_box_and_the_fleet_rules_pass_promtool(tmp_path):
    cfg = yaml.safe_load((DEPLOY / "prometheus" / "prometheus.yml").read_text())
    job = _prometheus_job(cfg)
    targets = [(t, sc.get("labels", {}).get("server_id")) for sc in job["static_configs"] for t in sc["targets"]]
    assert len(targets) >= 2, "one target is not a fleet"
    assert len({t for t, _ in targets}) == len(targets)
    ids = [i for _, i in targets]
    assert all(ids) and len(set(ids)) == len(ids), f"every box needs its own server_id: {ids}"
    # On Kubernetes every pod is a target (pod discovery), labelled with its pod name.
    kjob = _prometheus_job(yaml.safe_load(KUBE_PROM.read_text()))
    assert [s["role"] for s in kjob["kubernetes_sd_configs"]] == ["pod"]
    assert any(r.get("target_label") == "server_id" and r["source_labels"] == ["__meta_kubernetes_pod_name"]
               for r in kjob["relabel_configs"])
    rules = yaml.safe_load((DEPLOY / "prometheus" / "rules.yml").read_text())
    alerts = {r["alert"]: r for g in rules["groups"] for r in g["rules"] if "alert" in r}
    for a in ("ExogateBoxDownFleetServing", "ExogateFleetDown", "ExogateFleetOodRateHigh",
              "ExogateFleetDisengageRateHigh", "ExogateFleetModelVersionsDiffer"):
        assert a in alerts, a
    tests = yaml.safe_load((DEPLOY / "prometheus" / "rules_test.yml").read_text())
    tested = {t["alertname"] for case in tests["tests"] for t in case.get("alert_rule_test", [])
              if t.get("exp_alerts")}
    assert {a for a in alerts if "Fleet" in a} <= tested, "every fleet alert has a firing test case"
    promtool = shutil.which("promtool")
    need(promtool is not None, "promtool not installed")
    for args in (["check", "config", DEPLOY / "prometheus" / "prometheus.yml"],
                 ["check", "rules", DEPLOY / "prometheus" / "rules.yml"],
                 ["test", "rules", DEPLOY / "prometheus" / "rules_test.yml"]):
        r = subprocess.run([promtool, *map(str, args)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, f"promtool {args}: {r.stdout}{r.stderr}"


def _check_models(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(CHECK_MODELS), *args], capture_output=True, text=True,
                          timeout=60)


def test_check_fleet_models_compares_what_a_stream_depends_on():
    import importlib.util
    spec = importlib.util.spec_from_file_location("check_fleet_models", CHECK_MODELS)
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    m = {"name": "m", "version": 1, "threshold": 0.5, "window": 175, "path": "/a/m/1",
         "golden_max_deviation": 1e-7, "default": True}
    doc = {"models": [m], "statuses": [{"name": "m", "default_version": 1, "policy": "all"}], "routing": {}}
    other_box = {**doc, "models": [{**m, "path": "/b/m/1", "golden_max_deviation": 3e-7}]}
    assert check.compare({"a": check.fingerprint(doc), "b": check.fingerprint(other_box)}) == []
    retrained = {**doc, "models": [{**m, "threshold": 0.6}]}
    diff = check.compare({"a": check.fingerprint(doc), "b": check.fingerprint(retrained)})
    assert diff and diff[0] == "model m v1:", diff
    extra = {**doc, "models": [m, {**m, "version": 2}]}
    diff = check.compare({"a": check.fingerprint(doc), "b": check.fingerprint(extra)})
    assert "model m v2:" in diff and any("a: not loaded" in line for line in diff), diff


def test_check_fleet_models_on_real_boxes(tmp_path):
    token = tmp_path / "admin-token"
    token.write_text("f" * 64 + "\n")
    token.chmod(0o600)
    boxes = []
    try:
        for i in range(2):
            d = tmp_path / f"box{i}"
            d.mkdir()
            boxes.append(Server(d, extra_args=["--admin-token-file", str(token), "--protect-read"]))
        for b in boxes:
            b.wait_ready()
        urls = [f"http://{b.http}" for b in boxes]
        r = _check_models(*urls, "--token-file", str(token))
        assert r.returncode == 0, r.stdout + r.stderr
        assert "all 2 boxes serve the same models" in r.stdout and "ensemble-gait-phase v1" in r.stdout
        # Without the token a protected box cannot be asked: 2.
        r = _check_models(*urls)
        assert r.returncode == 2 and "401" in r.stderr, r.stdout + r.stderr
        # One box unloads a model: they disagree, and the output says which model and box.
        host, port = boxes[1].http.rsplit(":", 1)
        conn = http.client.HTTPConnection(host, int(port), timeout=10)
        conn.request("POST", "/v1/models/gan/unload", body=b"",
                     headers={"authorization": f"Bearer {'f' * 64}"})
        status = conn.getresponse().status
        conn.close()
        assert status == 200, status
        r = _check_models(*urls, "--token-file", str(token))
        assert r.returncode == 1, r.stdout + r.stderr
        assert "model gan v1:" in r.stdout and f"{urls[1]}: not loaded" in r.stdout, r.stdout
        # A box that is not there: 2.
        dead = socket_free_port()
        r = _check_models(urls[0], f"http://127.0.0.1:{dead}", "--token-file", str(token))
        assert r.returncode == 2 and f"127.0.0.1:{dead}" in r.stderr, r.stdout + r.stderr
    finally:
        for b in boxes:
            b.stop()


def socket_free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
