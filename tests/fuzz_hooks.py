"""schemathesis hooks for fuzzing the HTTP API (loaded with ``SCHEMATHESIS_HOOKS=tests.fuzz_hooks``).

Two checks replace schemathesis's own. ``not_a_server_error`` gives way to one that also
accepts the 504 of a body whose ``deadline_ms`` passed (a fuzzer sends 0 and 1 ms), and no
other 5xx. ``positive_data_acceptance`` gives way to the following. The OpenAPI schema of
``POST /predict`` states every rule JSON Schema can express (limits, non-empty ids and
lists, coordinate bounds, the model's dt and node types), so a schema-valid body must be
accepted, except where it breaks one of the few rules that relate fields to each other
(listed in the schema's description, `service.schemas.CROSS_FIELD_RULES`). This check
accepts a 422 for exactly those reasons and fails on any other rejection of a
schema-valid body: that would mean the schema promises more than the server accepts.
"""

from __future__ import annotations

import json
import re

import schemathesis

# (field, reason) patterns of the rules that JSON Schema cannot state.
CROSS_FIELD_REJECTIONS = (
    (r"agents\[\d+\]\.id", r"duplicate agent id "),
    (r"conditioning\.agent_id", r"no agent has id "),
    (r"conditioning\.plans\[\d+\]", r"must hold exactly horizon=\d+ positions"),
    (r"agents", r"the only agent is the conditioning agent"),
    (r"num_samples", r"the answer would hold \d+ positions .* more than the limit of \d+"),
)


def cross_field(status: int, text: str) -> bool:
    """Whether a rejection names one of the rules the schema cannot state."""
    if status != 422:
        return False
    try:
        body = json.loads(text)
    except ValueError:
        return False
    field, reason = str(body.get("field")), str(body.get("reason"))
    return any(re.fullmatch(f, field) and re.match(r, reason) for f, r in CROSS_FIELD_REJECTIONS)


@schemathesis.check
def positive_data_accepted_unless_cross_field(ctx, response, case) -> bool | None:
    """A schema-valid body gets no 422 but for a cross-field rule (413, 503 and 5xx are judged elsewhere)."""
    meta = case.meta
    if meta is None or not meta.generation.mode.is_positive or response.status_code != 422:
        return None
    if case.operation.path != "/predict" or cross_field(response.status_code, response.text):
        return None
    raise AssertionError(
        f"schema-valid request to {case.method} {case.path} rejected with {response.status_code} "
        f"for a reason the schema could state: {response.text[:300]}"
    )


@schemathesis.check
def no_server_error_but_an_expired_deadline(ctx, response, case) -> bool | None:
    """No 5xx answer, except a 504 ``deadline_exceeded`` to a body that set ``deadline_ms``."""
    if response.status_code < 500:
        return None
    body = case.body if isinstance(case.body, dict) else {}
    if response.status_code == 504 and body.get("deadline_ms") is not None:
        try:
            if json.loads(response.text).get("kind") == "deadline_exceeded":
                return None
        except ValueError:
            pass
    raise AssertionError(f"server error {response.status_code} for {case.method} {case.path}: {response.text[:300]}")
