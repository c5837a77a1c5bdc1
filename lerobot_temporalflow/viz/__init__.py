"""Pictures: flow-field arrows over frames."""
