"""The proto is the gRPC contract: generated code is current, every field is documented."""

from __future__ import annotations

import re
from pathlib import Path

from service import protogen


def test_generated_code_is_up_to_date_with_the_proto(tmp_path: Path) -> None:
    fresh = {p.relative_to(tmp_path) for p in protogen.generate(tmp_path)}
    committed = {
        p.relative_to(protogen.GEN_DIR) for p in protogen.GEN_DIR.rglob("*.py*") if "__pycache__" not in p.parts
    }
    assert fresh == committed, "service/gen/ has other files than `make proto` writes: run `make proto`"
    stale = [str(rel) for rel in sorted(fresh) if (tmp_path / rel).read_text() != (protogen.GEN_DIR / rel).read_text()]
    assert not stale, f"service/gen/ is out of date with proto/ ({stale}): run `make proto` and commit"


def test_generated_imports_are_package_relative() -> None:
    from service.gen.nhuman.v1 import predictor_pb2, predictor_pb2_grpc

    assert predictor_pb2.DESCRIPTOR.package == "nhuman.v1"
    assert hasattr(predictor_pb2_grpc, "PredictorStub")


_FIELD = re.compile(r"^\s*(optional |repeated )?[\w.]+ \w+ = \d+;")


def test_every_proto_field_is_documented() -> None:
    for path in protogen.proto_files():
        lines = path.read_text().splitlines()
        for n, line in enumerate(lines):
            if _FIELD.match(line) and "//" not in line:
                previous = lines[n - 1].strip() if n else ""
                assert previous.startswith("//"), f"{path.name}:{n + 1}: field without a comment: {line.strip()}"
