"""``llm``: S -> utterance by any OpenAI-compatible chat-completions server (the paper used Qwen3-8B).

Offline only: ``commnav collect --verbalise llm`` calls it to write a language subset; it is never
built inside ``env.step`` (``online = False``; the env refuses it). The prompt template is
``prompt.txt`` beside this file (``{facts}`` = S in words and numbers). Every reply is cached on disk
under a key of (model, sha256 of the template, the rendered prompt, the sampling settings), so a rerun
or a resumed run costs no request. Errors are :class:`LLMError` with one line naming the server and
the fix. Standard library only (urllib): no client package to install.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np

from commnav.tasks.config import TaskConfig
from commnav.tasks.verbalise.fields import NEAR, SFields, angle_deg, dist, read_fields, room_word, side
from commnav.tasks.verbalise.precise import BEARINGS, HEADINGS, sector

__all__ = [
    "DEFAULT_API_KEY_ENV",
    "DEFAULT_CACHE_DIR",
    "PROMPT_PATH",
    "LLMError",
    "LLMVerbaliser",
    "render_facts",
]

PROMPT_PATH = Path(__file__).with_name("prompt.txt")
#: Environment variable holding the API key (sent as a Bearer token; local servers need none).
DEFAULT_API_KEY_ENV = "COMMNAV_LLM_API_KEY"
DEFAULT_CACHE_DIR = Path("data/comm/llm_cache")
_THINK = re.compile(r"<think>.*?</think>", re.DOTALL)  # Qwen3's reasoning block, not part of the answer


class LLMError(ValueError):
    """A failed LLM call (one line: what happened, at which URL, and the fix). A ValueError: the fix is
    always the user's (URL, server, key, model, timeout), so the CLI prints it as one line, exit code 2."""


def _where(xy) -> str:
    x, y = xy
    deg = angle_deg(xy)
    words = BEARINGS[sector(BEARINGS, deg)][1][0].format(s=side(deg))
    return (
        f"{dist(xy):.1f} m away, {abs(deg):.0f} degrees to your {side(deg)} ({words}; "
        f"{abs(x):.1f} m {'in front of' if x >= 0 else 'behind'} you and {abs(y):.1f} m to your "
        f"{'left' if y >= 0 else 'right'})"
    )


def render_facts(f: SFields, cfg: TaskConfig) -> str:
    """S in words and numbers, one "- " line per known component (masked ones are left out)."""
    lines = []
    if f.seen:
        lines.append("- Have you seen the person the robot is looking for: yes.")
        if f.now:
            lines.append("- When: right now, you can see them.")
        elif f.x_t is not None:
            lines.append(f"- When you last saw them: {f.x_t * cfg.control_timestep:.1f} seconds ago.")
        if f.loc is not None:
            lines.append(f"- Where they were: {_where(f.loc)}.")
        if f.head is not None:
            deg = angle_deg(f.head)
            words = HEADINGS[sector(HEADINGS, deg)][1][0].format(s=side(deg))
            lines.append(
                f"- Which way they were walking: {abs(deg):.0f} degrees to your {side(deg)} of the way you "
                f"face ({words})."
            )
    elif f.x_h is not None:
        lines.append("- Have you seen the person the robot is looking for: no.")
    if f.origin is not None:
        if dist(f.origin) < NEAR:
            lines.append("- Where you came from: you have hardly moved recently.")
        else:
            lines.append(
                f"- Where you came from: you walked {f.path_len:.1f} m, starting {_where(f.origin)}."
            )
    return "\n".join(lines) if lines else "- You know nothing about them."


class LLMVerbaliser:
    """Client for ``POST {url}/chat/completions``; ``v(fields, rng) -> str`` (rng seeds the request)."""

    name = "llm"
    online = False  # network calls: offline (collect) only, never inside env.step

    def __init__(
        self,
        url: str = "http://127.0.0.1:8000/v1",
        model: str = "Qwen/Qwen3-8B",
        api_key_env: str = DEFAULT_API_KEY_ENV,
        timeout: float = 60.0,
        retries: int = 3,
        backoff: float = 1.0,
        temperature: float = 0.7,
        max_tokens: int = 120,
        cache_dir: str | Path | None = DEFAULT_CACHE_DIR,
        prompt_path: str | Path = PROMPT_PATH,
        workers: int = 1,
        cfg: TaskConfig | None = None,
    ):
        if not url.startswith(("http://", "https://")):
            raise ValueError(f"--llm-url {url!r} is not an http(s) URL: use e.g. http://127.0.0.1:8000/v1")
        if timeout <= 0 or retries < 0 or backoff < 0 or workers < 1:
            raise ValueError(
                f"bad LLM client settings (timeout={timeout}, retries={retries}, backoff={backoff}, "
                f"workers={workers}): use timeout > 0, retries >= 0, backoff >= 0, workers >= 1"
            )
        base = url.rstrip("/")
        self.endpoint = base if base.endswith("/chat/completions") else base + "/chat/completions"
        self.model, self.api_key_env = model, api_key_env
        self.timeout, self.retries, self.backoff = float(timeout), int(retries), float(backoff)
        self.temperature, self.max_tokens, self.workers = float(temperature), int(max_tokens), int(workers)
        self.cfg = cfg or TaskConfig()
        self.prompt_path = Path(prompt_path)
        try:
            self.template = Path(prompt_path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ValueError(f"cannot read the LLM prompt template {prompt_path}: {exc.strerror}") from None
        if "{facts}" not in self.template:
            raise ValueError(f"prompt template {prompt_path} has no {{facts}} slot: add one where S goes")
        self.template_sha = hashlib.sha256(self.template.encode("utf-8")).hexdigest()
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.requests = 0  # HTTP requests sent (cache hits send none)
        self._sleep = time.sleep

    # --- prompt and cache ---------------------------------------------------------------------------
    def prompt(self, fields) -> str:
        return self.template.replace("{facts}", render_facts(read_fields(fields), self.cfg))

    def _key(self, prompt: str, seed: int) -> str:
        ident = {
            "model": self.model,
            "template_sha256": self.template_sha,
            "prompt": prompt,
            "temperature": self.temperature,
            "max_tokens": self.max_tokens,
            "seed": seed,
        }
        return hashlib.sha256(json.dumps(ident, sort_keys=True).encode("utf-8")).hexdigest()

    def _cache_path(self, key: str) -> Path | None:
        return None if self.cache_dir is None else self.cache_dir / key[:2] / f"{key}.json"

    def _cache_get(self, key: str) -> str | None:
        path = self._cache_path(key)
        if path is None or not path.is_file():
            return None
        try:
            return json.loads(path.read_text(encoding="utf-8"))["utterance"]
        except (OSError, ValueError, KeyError, TypeError):
            return None  # a damaged entry is just a miss: the request is made again and rewritten

    def _cache_put(self, key: str, prompt: str, text: str) -> None:
        path = self._cache_path(key)
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".json")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump({"model": self.model, "prompt": prompt, "utterance": text}, fh)
        os.replace(tmp, path)

    # --- HTTP ---------------------------------------------------------------------------------------
    def _post(self, body: dict) -> dict:
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.api_key_env)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        req = urllib.request.Request(
            self.endpoint, data=json.dumps(body).encode("utf-8"), headers=headers, method="POST"
        )
        last = ""
        for attempt in range(self.retries + 1):
            if attempt:
                self._sleep(self.backoff * 2 ** (attempt - 1))
            self.requests += 1
            try:
                with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                    raw = resp.read()
            except urllib.error.HTTPError as exc:
                if exc.code in (401, 403):
                    raise LLMError(
                        f"LLM server at {self.endpoint} refused the request (HTTP {exc.code}): set the API "
                        f"key in ${self.api_key_env}"
                    ) from None
                if exc.code not in (408, 429) and exc.code < 500:
                    raise LLMError(
                        f"LLM server at {self.endpoint} rejected the request (HTTP {exc.code}): check "
                        f"--llm-model {self.model!r} and --llm-url"
                    ) from None
                last = f"HTTP {exc.code}"
                continue
            except TimeoutError:  # socket.timeout is TimeoutError since 3.10
                last = f"timed out after {self.timeout:g} s"
                continue
            except urllib.error.URLError as exc:
                if isinstance(exc.reason, TimeoutError):
                    last = f"timed out after {self.timeout:g} s"
                    continue
                last = f"unreachable ({exc.reason})"
                continue
            except (ConnectionError, OSError) as exc:
                last = f"unreachable ({exc})"
                continue
            try:
                return json.loads(raw)
            except ValueError:
                raise LLMError(
                    f"LLM server at {self.endpoint} returned invalid JSON ({raw[:60]!r}): is --llm-url an "
                    "OpenAI-compatible /v1 endpoint?"
                ) from None
        fix = (
            "raise --llm-timeout or check the server" if "timed out" in last else "start it or fix --llm-url"
        )
        raise LLMError(f"LLM server at {self.endpoint} {last} ({self.retries + 1} tries): {fix}")

    def _reply_text(self, data) -> str:
        try:
            text = data["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError):
            raise LLMError(
                f"LLM server at {self.endpoint} sent no choices[0].message.content "
                f"(got {json.dumps(data)[:80]}): is it an OpenAI-compatible chat-completions endpoint?"
            ) from None
        if not isinstance(text, str):
            raise LLMError(f"LLM server at {self.endpoint} sent a non-text message content: {text!r:.60}")
        text = " ".join(_THINK.sub("", text).split()).strip().strip('"').strip()
        if not text:
            raise LLMError(
                f"LLM server at {self.endpoint} sent an empty answer: check --llm-model {self.model!r}"
            )
        return text

    # --- the verbaliser -----------------------------------------------------------------------------
    def __call__(self, fields, rng: np.random.Generator | None = None) -> str:
        rng = np.random.default_rng(0) if rng is None else rng
        prompt = self.prompt(fields)
        seed = int(rng.integers(2**31))
        key = self._key(prompt, seed)
        cached = self._cache_get(key)
        if cached is not None:
            return cached
        # A reply naming a room breaks the task's rule (egocentric only): ask again with the next seed.
        for extra in range(3):
            body = {
                "model": self.model,
                "messages": [{"role": "user", "content": prompt}],
                "temperature": self.temperature,
                "max_tokens": self.max_tokens,
                "seed": seed + extra,
            }
            text = self._reply_text(self._post(body))
            word = room_word(text)
            if word is None:
                self._cache_put(key, prompt, text)
                return text
        raise LLMError(
            f"LLM {self.model!r} at {self.endpoint} named a place ({word!r}) in 3 answers: tighten the "
            f"prompt template {self.prompt_path}"
        )
