"""The served system's core: runtime, control loop, lease and access, recording, task store and
runner, scheduling, process lifetime. The faces (`webapp.api`, `webapp.viewer`, `webapp.cli`)
sit on top of it; nothing here imports the simulator (docs/architecture.md)."""
