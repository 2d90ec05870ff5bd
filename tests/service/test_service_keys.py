"""The key rule (ugm.security, shared with the page): 16+ characters, not on the shipped denylist, never logged
(WebSocket query strings included), ``ugm serve --generate-key``, and an older config's weak key refused with
how to make a strong one."""

from __future__ import annotations

import asyncio
import os
import re
import subprocess
import sys
import time

import pytest
import websockets
import yaml
from service_harness import API_KEY, OTHER_KEY, REPO, free_port
from websockets.exceptions import InvalidStatus

from ugm.security import MIN_KEY_LEN, SecurityError, denylist, generate_key, key_problem, redact, validate_keys


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("UGM_")}
    env["PYTHONPATH"] = str(REPO)
    return env


@pytest.mark.parametrize(
    "key",
    ["password", "Password", "change-me-please", "CHANGE-ME-PLEASE", "passwordpassword", "0123456789abcdef"],
)
def test_published_and_common_keys_are_refused_whatever_their_length(key):
    with pytest.raises(SecurityError, match="published example or a common password") as e:
        validate_keys([API_KEY, key])
    assert "entry 2" in str(e.value) and "ugm serve --generate-key" in str(e.value)
    with pytest.raises(SecurityError) as other:
        validate_keys([API_KEY, "letmeinletmein"])
    assert str(e.value) == str(other.value)  # the message never quotes the key


@pytest.mark.parametrize("n", [1, 8, MIN_KEY_LEN - 1])
def test_short_keys_are_refused_with_how_to_make_one(n):
    key = generate_key()[:n]
    with pytest.raises(SecurityError, match=f"shorter than {MIN_KEY_LEN}") as e:
        validate_keys([key])
    assert "ugm serve --generate-key" in str(e.value)
    assert validate_keys([generate_key()[:MIN_KEY_LEN]])  # 16 random characters pass


def test_keys_with_surrounding_spaces_are_refused():
    assert key_problem(f" {API_KEY}") is not None and key_problem(f"{API_KEY}\n") is not None


def _literal_keys(text: str) -> list[str]:
    """Key values written in a document: after UGM_API_KEY=, in an X-API-Key header, in an api_keys list."""
    out = re.findall(r"UGM_API_KEY=([^\s\"'`]+)", text)
    out += re.findall(r"X-API-Key:\s*([^\s\"'`]+)", text)
    for group in re.findall(r"api_keys:\s*\[([^\]]*)\]", text):
        out += [v.strip().strip("'\"") for v in group.split(",") if v.strip()]
    return out


def test_every_example_key_in_the_docs_is_refused():
    """A reader who copies an example gets a refusal, not a server with a public key."""
    assert _literal_keys("UGM_API_KEY=change-me-please ugm serve; api_keys: [a-key, 'b']") == [
        "change-me-please",
        "a-key",
        "b",
    ]
    docs = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md")), *sorted((REPO / "examples").glob("*.py"))]
    seen = []
    for path in docs:
        for value in _literal_keys(path.read_text()):
            if value.startswith("$") or value in ("***", "<key>"):  # a shell expansion or a mask
                continue
            seen.append(value)
            assert key_problem(value) is not None, f"{path.name}: example key {value!r} would be accepted"
    for old in ("change-me-please", "s3cret-key", "test-key-0123456789", "second-key-abcdefgh", "env-key-987654321"):
        assert old in denylist()  # the examples the repository has printed


def test_the_denylist_ships_as_package_data():
    text = (REPO / "pyproject.toml").read_text()
    block = text.split("[tool.setuptools.package-data]", 1)[1].splitlines()[1]
    assert '"*.txt"' in block, block
    assert (REPO / "ugm" / "key_denylist.txt").is_file() and len(denylist()) > 50


def test_generate_key_prints_a_strong_key_and_exits():
    keys = []
    for _ in range(2):
        p = subprocess.run(
            [sys.executable, "-m", "ugm", "serve", "--generate-key"],
            capture_output=True,
            text=True,
            env=_env(),
            timeout=120,
        )
        assert p.returncode == 0, p.stderr
        lines = p.stdout.splitlines()
        assert len(lines) == 1
        keys.append(lines[0])
    assert keys[0] != keys[1]
    assert validate_keys(keys) == tuple(keys) and all(len(k) >= 40 for k in keys)


@pytest.mark.parametrize("key", ["change-me-please", "eight-ch", "short-but-8+"])
def test_an_older_config_with_a_weak_key_is_refused(tmp_path, key):
    """Keys of 8+ characters passed before; the server now refuses them at start, saying how to make one."""
    cfg = tmp_path / "service.yaml"
    cfg.write_text(yaml.safe_dump({"service": {"api_keys": [key], "port": free_port(), "audit_log": "a.jsonl"}}))
    p = subprocess.run(
        [sys.executable, "-m", "ugm", "--config", str(cfg), "serve"],
        capture_output=True,
        text=True,
        env=_env(),
        cwd=tmp_path,
        timeout=120,
    )
    assert p.returncode == 2, (p.stdout, p.stderr)
    err = " ".join(p.stderr.split())  # rich wraps the line to the terminal width
    assert "service.api_keys entry 1" in err and "ugm serve --generate-key" in err and "Traceback" not in err


def test_redact_blanks_key_values_in_urls():
    line = f'127.0.0.1:5 - "WebSocket /v1/x/stream?key={API_KEY}&api_key={OTHER_KEY}&token=t0k&n=2" 403'
    out = redact(line)
    assert API_KEY not in out and OTHER_KEY not in out and "t0k" not in out
    assert "key=***" in out and "api_key=***" in out and "token=***" in out and "n=2" in out
    assert redact("monkey=banana") == "monkey=banana"


def test_a_key_in_a_websocket_query_string_never_reaches_the_log(server):
    """uvicorn logs a refused WebSocket with its path and query string; the key must not be in that line."""
    leaked = [API_KEY, OTHER_KEY, generate_key()]
    base = server.url.replace("http://", "ws://") + "/v1/monitor/sessions/x/stream"
    urls = [f"{base}?key={leaked[0]}", f"{base}?api_key={leaked[1]}&x=1", f"{base}?token={leaked[2]}"]

    async def attempt(url: str) -> None:
        async with websockets.connect(url, open_timeout=5):
            pass

    for url in urls:
        with pytest.raises(InvalidStatus):
            asyncio.run(attempt(url))
    time.sleep(0.5)  # the server writes its log lines after the handshake
    log = server.log_text()
    assert "WebSocket /v1/monitor/sessions/x/stream?key=***" in log  # the line is there...
    for secret in leaked:
        assert secret not in log  # ...without the key


def test_text_log_format_is_redacted_too(tmp_path):
    import logging

    from ugm.service.logs import JsonFormatter, TextFormatter

    rec = logging.LogRecord(
        "uvicorn.error", logging.INFO, __file__, 1, '%s - "WebSocket %s" 403', ("c", "/s?key=" + API_KEY), None
    )
    for fmt in (TextFormatter(), JsonFormatter()):
        out = fmt.format(rec)
        assert API_KEY not in out and "key=***" in out


def test_serve_help_names_generate_key():
    p = subprocess.run(
        [sys.executable, "-m", "ugm", "serve", "--help"], capture_output=True, text=True, env=_env(), timeout=120
    )
    assert "--generate-key" in p.stdout
