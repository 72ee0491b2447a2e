"""Navigation policies as pure functions of (params, config, obs, instruction, carry)."""
