"""The client's own copy of the gRPC code generated from ``proto/nhuman/v1/predictor.proto``.

A planner installs the client side only, so ``clients`` does not import ``service.gen``:
this is the same protoc output under another package. Both copies register the same
serialized file in protobuf's default pool, which accepts identical duplicates, so the
service and the client can share one process (as the integration tests do).

``make proto`` writes it (with the service's copy); ``tests/test_clients_proto.py``
fails when it differs from what ``proto/`` gives.
"""
