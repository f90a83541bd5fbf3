"""Driver contract tests (one module per role) and the fakes of vendor SDKs they use."""
