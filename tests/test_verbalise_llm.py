"""The LLM verbaliser's client against a stand-in OpenAI-compatible server on 127.0.0.1 (no network)."""

from __future__ import annotations

import json
import socket
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from commnav.tasks.verbalise import LLMError, LLMVerbaliser, make_verbaliser, verbalise_split
from tests.test_verbalise_voices import dataset, inst

ANSWER = "I saw them about 4 m in front of me and slightly to my right; they were heading left."


class StandIn:
    """A chat-completions server whose behaviour the test sets: ok | slow | badjson | nocontent |
    flaky (HTTP 500 `fail` times, then ok) | 401 | room."""

    def __init__(self):
        self.mode, self.fail, self.delay = "ok", 0, 0.0
        self.bodies, self.headers = [], []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # keep pytest output clean
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.bodies.append(body)
                outer.headers.append(dict(self.headers))
                assert self.path == "/v1/chat/completions"
                mode = outer.mode
                if mode == "slow":
                    time.sleep(outer.delay)
                if mode == "flaky" and outer.fail > 0:
                    outer.fail -= 1
                    return self._send(500, b'{"error": "overloaded"}')
                if mode == "401":
                    return self._send(401, b'{"error": "no key"}')
                if mode == "badjson":
                    return self._send(200, b"<html>not json</html>")
                if mode == "nocontent":
                    return self._send(200, json.dumps({"choices": []}).encode())
                text = (
                    "I saw them in the kitchen." if mode == "room" else f"<think>x_h is 1</think>\n {ANSWER}"
                )
                reply = {"choices": [{"message": {"role": "assistant", "content": text}}]}
                self._send(200, json.dumps(reply).encode())

            def _send(self, code, data):
                try:
                    self.send_response(code)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except OSError:  # the client gave up (timeout test)
                    pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self):
        self.server.shutdown()
        self.server.server_close()


@pytest.fixture
def server():
    s = StandIn()
    yield s
    s.close()


def client(url, tmp_path, **kw):
    kw = {
        "model": "qwen3-8b",
        "timeout": 5.0,
        "retries": 2,
        "backoff": 0.0,
        "cache_dir": tmp_path / "cache",
        **kw,
    }
    return LLMVerbaliser(url=url, **kw)


def test_success_sends_the_facts_and_strips_reasoning(server, tmp_path, monkeypatch):
    monkeypatch.setenv("COMMNAV_LLM_API_KEY", "sk-test")
    v = client(server.url, tmp_path)
    text = v(inst(), np.random.default_rng(0))
    assert text == ANSWER
    (body,) = server.bodies
    assert body["model"] == "qwen3-8b" and isinstance(body["seed"], int)
    prompt = body["messages"][0]["content"]
    assert "5.3 seconds ago" in prompt and "4.0 m away" in prompt and "slightly to my right" in prompt
    assert "Never name rooms" in prompt and "{facts}" not in prompt
    assert server.headers[0]["Authorization"] == "Bearer sk-test"
    unseen = v.prompt(inst(x_h=0))
    assert "looking for: no." in unseen and "Where they were" not in unseen


def test_cache_hit_sends_nothing_even_with_the_server_gone(server, tmp_path):
    v = client(server.url, tmp_path)
    first = v(inst(), np.random.default_rng(0))
    assert v.requests == 1
    server.close()
    again = client(server.url, tmp_path, retries=0)
    assert again(inst(), np.random.default_rng(0)) == first
    assert again.requests == 0
    # the key holds the model and the template: a change is a miss (and here: the server is down)
    with pytest.raises(LLMError, match="unreachable"):
        client(server.url, tmp_path, retries=0, model="other")(inst(), np.random.default_rng(0))
    other_prompt = tmp_path / "prompt.txt"
    other_prompt.write_text("Say it briefly.\n{facts}\n")
    with pytest.raises(LLMError, match="unreachable"):
        client(server.url, tmp_path, retries=0, prompt_path=other_prompt)(inst(), np.random.default_rng(0))


def test_timeout_retries_then_one_line_error(server, tmp_path):
    server.mode, server.delay = "slow", 1.0
    v = client(server.url, tmp_path, timeout=0.2, retries=1)
    with pytest.raises(LLMError) as info:
        v(inst(), np.random.default_rng(0))
    msg = str(info.value)
    assert "timed out after 0.2 s (2 tries)" in msg and "--llm-timeout" in msg and "\n" not in msg
    assert v.requests == 2


def test_bad_json_and_missing_content(server, tmp_path):
    server.mode = "badjson"
    with pytest.raises(LLMError, match="returned invalid JSON .*OpenAI-compatible"):
        client(server.url, tmp_path)(inst(), np.random.default_rng(0))
    server.mode = "nocontent"
    with pytest.raises(LLMError, match=r"no choices\[0\]\.message\.content"):
        client(server.url, tmp_path)(inst(), np.random.default_rng(0))


def test_server_down(tmp_path):
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()  # nothing listens there now
    v = client(f"http://127.0.0.1:{port}/v1", tmp_path, retries=2)
    with pytest.raises(LLMError, match=r"unreachable .*\(3 tries\): start it or fix --llm-url"):
        v(inst(), np.random.default_rng(0))
    assert v.requests == 3


def test_retries_with_backoff_recover(server, tmp_path):
    server.mode, server.fail = "flaky", 2
    v = client(server.url, tmp_path, retries=2, backoff=0.5)
    sleeps = []
    v._sleep = sleeps.append
    assert v(inst(), np.random.default_rng(0)) == ANSWER
    assert sleeps == [0.5, 1.0] and v.requests == 3  # exponential backoff between tries


def test_auth_error_and_room_names(server, tmp_path):
    server.mode = "401"
    with pytest.raises(LLMError, match=r"HTTP 401.*COMMNAV_LLM_API_KEY"):
        client(server.url, tmp_path)(inst(), np.random.default_rng(0))
    server.mode = "room"
    with pytest.raises(LLMError, match="named a place .*kitchen"):
        client(server.url, tmp_path)(inst(), np.random.default_rng(0))
    assert len({b["seed"] for b in server.bodies[1:]}) == 3  # asked again with other seeds


def test_bad_settings():
    with pytest.raises(ValueError, match="not an http"):
        LLMVerbaliser(url="127.0.0.1:8000")
    with pytest.raises(ValueError, match="timeout > 0"):
        LLMVerbaliser(timeout=0)
    assert (
        make_verbaliser("llm", url="http://127.0.0.1:1/v1").endpoint
        == "http://127.0.0.1:1/v1/chat/completions"
    )


def test_verbalise_split_with_the_llm(server, tmp_path):
    ds = dataset(n=30)
    v = client(server.url, tmp_path, workers=3)
    out = tmp_path / "llm.jsonl"
    assert verbalise_split(ds, "train", v, 20, 0, out)["written"] == 20
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["index"] for r in rows] == sorted(r["index"] for r in rows)
    assert {r["utterance"] for r in rows} == {ANSWER} and {r["verbaliser"] for r in rows} == {"llm"}
    # rerun into a new file: every reply comes from the cache
    again = client(server.url, tmp_path)
    verbalise_split(ds, "train", again, 20, 0, tmp_path / "llm2.jsonl")
    assert again.requests == 0


def test_cli_reports_an_llm_failure_as_one_line(tmp_path):
    """`commnav collect --verbalise llm` with the server down: 'error: ...' and exit code 2, not a
    traceback (LLMError is a user error: the fix is the URL, the server, the key or the timeout)."""
    from commnav_cli.main import is_user_error

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    with pytest.raises(LLMError) as info:
        client(f"http://127.0.0.1:{port}/v1", tmp_path, retries=0)(inst(), np.random.default_rng(0))
    assert is_user_error(info.value)
