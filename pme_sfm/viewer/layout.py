"""The viewer's layout (a Rerun blueprint): the 3D view and the summary, one 2D view per camera."""
from __future__ import annotations

from pme_sfm.viewer.data import ViewData


def blueprint(data: ViewData):
    """The layout: the 3D view and the summary on the left, one 2D view per camera on the right."""
    import rerun.blueprint as rrb

    left = rrb.Vertical(rrb.Spatial3DView(name="3D", origin="world"),
                        rrb.TextDocumentView(name="summary", origin="summary"), row_shares=[4, 1])
    time_panel = rrb.TimePanel(timeline="frame", fps=data.fps or 30.0, state="collapsed")
    if data.scene is None:
        return rrb.Blueprint(left, time_panel, collapse_panels=True)
    views = [rrb.Spatial2DView(name=name, origin=f"world/cameras/{name}", visual_bounds=rrb.VisualBounds2D(
        x_range=[0, vc.camera.width * vc.view_scale], y_range=[0, vc.camera.height * vc.view_scale]))
        for name, vc in data.cameras.items()]
    return rrb.Blueprint(rrb.Horizontal(left, rrb.Grid(*views), column_shares=[3, 2]), time_panel,
                         collapse_panels=True)
