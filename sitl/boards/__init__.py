"""Stand-in flight controllers: processes that speak a real board's HITL protocol, for tests."""
