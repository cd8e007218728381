"""The client's copy of the generated gRPC code is what ``make proto`` gives from proto/ today."""

from __future__ import annotations

from pathlib import Path

from service import protogen


def test_client_grpc_code_matches_the_protos(tmp_path: Path) -> None:
    fresh = {
        str(p.relative_to(tmp_path)): p.read_text() for p in protogen.generate(tmp_path) if p.name != "__init__.py"
    }
    gen = protogen.CLIENT_GEN_DIR
    committed = {str(p.relative_to(gen)): p.read_text() for p in sorted(gen.rglob("*_pb2*.py*"))}
    assert sorted(committed) == sorted(fresh), "clients/_proto/ has other files than `make proto` writes"
    stale = [name for name in fresh if fresh[name] != committed[name]]
    assert stale == [], f"stale client gRPC code: {stale}; run `make proto` and commit"


def test_client_and_service_protobuf_classes_are_one_and_the_same() -> None:
    from clients._proto.nhuman.v1 import predictor_pb2 as client_pb
    from service.gen.nhuman.v1 import predictor_pb2 as service_pb

    assert client_pb.PredictRequest.DESCRIPTOR.full_name == service_pb.PredictRequest.DESCRIPTOR.full_name
    message = client_pb.PredictRequest(dt=0.4, agents=[client_pb.Agent(id="a", type="PEDESTRIAN")])
    assert service_pb.PredictRequest.FromString(message.SerializeToString()).agents[0].id == "a"
