"""The browser's 3D view of the served arm (viser): `webapp.viewer.viewer.Viewer`.

Modules: `arm_mesh` (tube geometry along the PCC arcs), `arm_view`, `objects_view`,
`traces`, `workspace_view` (scene layers), `target_gizmo` (drag → target), `panels` and
`status` (GUI), `pick_plan` (what the pick-and-place button asks for), `commands` (requests
handed to the runtime's loop), `redraw` (the viewer's rate and when the arm is redrawn).
"""
