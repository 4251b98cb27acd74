"""Generated protobuf and gRPC stubs for reward.v1 (do not edit: run clients/python/generate_stubs.py).

They are committed so that installing the package needs neither protoc nor the proto files; a test
regenerates them from proto/ and fails on any difference.
"""
