"""Drawing results on images (OpenCV, imported only when drawing): `overlays` (detection boxes with scores, used by
detect, segment and label), `segmentation` (instance masks in their own colours, and the same as Foxglove
ImageAnnotations), `workspace_view` (a workspace from above and from the side: fruits, boxes, approaches)."""

from harvestcli.core.render.overlays import draw_detections, overlay_name, write_overlay

__all__ = ["draw_detections", "overlay_name", "write_overlay"]
