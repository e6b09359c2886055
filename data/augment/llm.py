"""A cached client for OpenAI-compatible chat completions, returning strict JSON.

`--llm openai:<model>` / `--prompts llm:<model>` talk to any server that speaks the
chat-completions protocol (OpenAI, vLLM, Ollama, llama.cpp): the base URL and key come from
OPENAI_BASE_URL and OPENAI_API_KEY, exactly as the `openai` client reads them.

Every call is cached on disk under sha256(model, messages, params). A rerun finds every answer
in the cache and sends nothing (it runs offline, and the client is not even constructed), so its
output is identical. The answer of a request is final once cached: valid JSON, or "invalid"
after the repair attempts, so reruns also drop the same items. Transport failures that outlive
the client's retries (timeouts, 429, 5xx; the `openai` client backs off exponentially and honours
Retry-After) are not cached: the item is dropped for this run and asked again next time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

from iga_jax import io
from iga_jax.errors import IgaError

CACHE_VERSION = 1


def cache_key(model: str, messages: list[dict], params: dict) -> str:
    """sha256 of the canonical JSON of (model, messages, params): the identity of a request."""
    doc = {"v": CACHE_VERSION, "model": model, "messages": messages, "params": params}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()).hexdigest()


def validate_json(obj: Any, schema: dict, where: str = "$") -> str | None:
    """The first violation of a small JSON-Schema subset (type, properties, required,
    additionalProperties, items, minItems, maxItems, minLength, maxLength), or None.

    Written out rather than using jsonschema so the contract the LLM must meet is visible here
    and the error message can be fed back to it verbatim."""
    t = schema.get("type")
    types = {"object": dict, "array": list, "string": str, "integer": int, "number": (int, float), "boolean": bool}
    if t and not isinstance(obj, types[t]) or (t in ("integer", "number") and isinstance(obj, bool)):
        return f"{where}: expected {t}, found {type(obj).__name__}"
    if t == "object":
        for k in schema.get("required", []):
            if k not in obj:
                return f"{where}: missing key {k!r}"
        props = schema.get("properties", {})
        if schema.get("additionalProperties") is False:
            extra = sorted(set(obj) - set(props))
            if extra:
                return f"{where}: unexpected key(s) {extra}"
        for k, sub in props.items():
            if k in obj:
                err = validate_json(obj[k], sub, f"{where}.{k}")
                if err:
                    return err
    if t == "array":
        if len(obj) < schema.get("minItems", 0):
            return f"{where}: expected at least {schema['minItems']} items, found {len(obj)}"
        if "maxItems" in schema and len(obj) > schema["maxItems"]:
            return f"{where}: expected at most {schema['maxItems']} items, found {len(obj)}"
        for i, v in enumerate(obj):
            err = validate_json(v, schema.get("items", {}), f"{where}[{i}]")
            if err:
                return err
    if t == "string":
        if len(obj.strip()) < schema.get("minLength", 0):
            return f"{where}: string shorter than {schema['minLength']}"
        if "maxLength" in schema and len(obj) > schema["maxLength"]:
            return f"{where}: string longer than {schema['maxLength']}"
    return None


def parse_json_reply(text: str | None, schema: dict) -> tuple[Any, str | None]:
    """(value, None) for a reply that is JSON meeting the schema, else (None, why). A reply fenced
    in ```json ... ``` is accepted: small local models add fences even when told not to."""
    if text is None:
        return None, "empty reply"
    s = text.strip()
    if s.startswith("```"):
        s = s.split("\n", 1)[1] if "\n" in s else ""
        s = s.rsplit("```", 1)[0]
    try:
        obj = json.loads(s)
    except json.JSONDecodeError as e:
        return None, f"not JSON ({e.msg} at char {e.pos})"
    err = validate_json(obj, schema)
    return (None, err) if err else (obj, None)


@dataclasses.dataclass
class Stats:
    requests: int = 0  # HTTP calls that reached the chat-completions endpoint (counted by us, retries by the client not included)
    cache_hits: int = 0
    repairs: int = 0  # replies that did not parse and were asked again
    invalid: int = 0  # requests dropped: still not valid JSON after the repair attempts
    transport_failures: int = 0  # requests dropped: timeout / 429 / 5xx after the client's retries

    def add(self, other: Stats) -> None:
        for f in dataclasses.fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))


@dataclasses.dataclass
class Reply:
    value: Any  # the parsed JSON, or None when dropped
    key: str  # cache key
    cached: bool
    model: str | None = None  # what the server says it ran
    system_fingerprint: str | None = None
    error: str | None = None


@dataclasses.dataclass
class ChatJSON:
    """JSON answers from an OpenAI-compatible chat-completions endpoint, cached on disk.

    model: the model name sent to the server. cache_dir: one JSON file per request.
    timeout (s) and max_retries are the `openai` client's own (it retries timeouts, 408, 409,
    429 and 5xx with exponential backoff and jitter, honouring Retry-After). repair_attempts:
    how many times a reply that is not valid JSON for the schema is sent back with the error.
    """

    model: str
    cache_dir: Path
    _: dataclasses.KW_ONLY
    base_url: str | None = None
    api_key: str | None = None
    timeout: float = 60.0
    max_retries: int = 4
    repair_attempts: int = 2
    temperature: float = 0.7
    stats: Stats = dataclasses.field(default_factory=Stats, init=False)
    _client: Any = dataclasses.field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.cache_dir = Path(self.cache_dir)

    def fingerprint(self) -> dict:
        return {"backend": "openai-compatible", "model": self.model, "base_url": self._base_url()}

    def _base_url(self) -> str:
        return self.base_url or os.environ.get("OPENAI_BASE_URL") or "https://api.openai.com/v1"

    def client(self):
        """The `openai` client, built on the first cache miss only (a cached rerun needs no key)."""
        if self._client is None:
            try:
                import openai
            except ImportError:
                raise IgaError("--llm openai:<model> needs the `openai` package: pip install 'iga-jax[augment]'") from None
            key = self.api_key or os.environ.get("OPENAI_API_KEY")
            if not key:
                raise IgaError(f"OPENAI_API_KEY is not set (needed for model {self.model!r} at {self._base_url()}; local servers accept any value)")
            self._client = openai.OpenAI(base_url=self._base_url(), api_key=key, timeout=self.timeout, max_retries=self.max_retries)
        return self._client

    def _path(self, key: str) -> Path:
        return self.cache_dir / key[:2] / f"{key}.json"

    def ask(self, messages: list[dict], schema: dict, *, seed: int = 0, schema_name: str = "answer") -> Reply:
        """The JSON reply to `messages` that meets `schema` (cached), or a Reply with value None."""
        params = {"temperature": self.temperature, "seed": int(seed), "schema": schema}
        key = cache_key(self.model, messages, params)
        path = self._path(key)
        if path.is_file():
            doc = json.loads(path.read_text())
            self.stats.cache_hits += 1
            if doc["status"] == "invalid":
                self.stats.invalid += 1
            return Reply(doc.get("value"), key, True, doc.get("model"), doc.get("system_fingerprint"), doc.get("error"))
        import openai

        client = self.client()
        convo = list(messages)
        raw_replies, err = [], None
        model_ret = fp = None
        for attempt in range(self.repair_attempts + 1):
            try:
                self.stats.requests += 1
                resp = client.chat.completions.create(
                    model=self.model, messages=convo, temperature=self.temperature, seed=int(seed),
                    response_format={"type": "json_schema", "json_schema": {"name": schema_name, "strict": True, "schema": schema}},
                )
            except (openai.APITimeoutError, openai.RateLimitError, openai.InternalServerError) as e:
                self.stats.transport_failures += 1
                return Reply(None, key, False, error=f"{type(e).__name__}: {e}")
            except openai.APIConnectionError as e:
                raise IgaError(f"cannot reach the chat-completions server at {self._base_url()} ({e}); set OPENAI_BASE_URL") from None
            except openai.APIStatusError as e:  # 400/401/403/404: a setup problem that retrying will not fix
                raise IgaError(f"{self._base_url()}: model {self.model!r}: HTTP {e.status_code}: {e.message}") from None
            model_ret, fp = resp.model, getattr(resp, "system_fingerprint", None)
            text = resp.choices[0].message.content if resp.choices else None
            raw_replies.append(text)
            value, err = parse_json_reply(text, schema)
            if value is not None:
                self._store(path, {"status": "ok", "value": value, "model": model_ret, "system_fingerprint": fp, "replies": raw_replies, "request": {"model": self.model, "messages": messages, "params": params}})
                return Reply(value, key, False, model_ret, fp)
            if attempt < self.repair_attempts:
                self.stats.repairs += 1
                convo = [*convo, {"role": "assistant", "content": text or ""},
                         {"role": "user", "content": f"That reply is invalid: {err}. Answer again with only a JSON object that meets the schema."}]
        self.stats.invalid += 1
        self._store(path, {"status": "invalid", "value": None, "error": err, "model": model_ret, "system_fingerprint": fp, "replies": raw_replies, "request": {"model": self.model, "messages": messages, "params": params}})
        return Reply(None, key, False, model_ret, fp, err)

    def _store(self, path: Path, doc: dict) -> None:
        io.atomic_write_json(path, doc)


def parse_source(spec: str, *, flag: str, allow: tuple[str, ...]) -> tuple[str, str | None]:
    """'templates' -> ('templates', None); 'openai:gpt-4o-mini' / 'llm:qwen2.5' -> ('openai', model)."""
    if spec == "templates" and "templates" in allow:
        return "templates", None
    for prefix in allow:
        if prefix != "templates" and spec.startswith(prefix + ":"):
            model = spec[len(prefix) + 1 :]
            if model.startswith("openai:"):  # llm:openai:<model> reads naturally too
                model = model[len("openai:") :]
            if not model:
                break
            return "openai", model
    forms = " or ".join("templates" if a == "templates" else f"{a}:<model>" for a in allow)
    raise IgaError(f"{flag}: expected {forms}, found {spec!r}")
