"""The operator console tested in a real browser (`make test-ui`)."""
