"""OCDrive world: urban town and highway scenes on highway-env."""
