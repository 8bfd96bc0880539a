"""The environments a user names with --env, and the collector that steps them."""
