"""``WS/report.html``: one self-contained page about a reconstruction workspace.

What ``summary.json`` says (counts, seconds per stage, what the mesh clean-up removed, the
texture), the pictures the run made, and the textured model in an interactive 3D view
(``@google/model-viewer``, shipped in ``vendor/`` with its licences). Everything is inside
the page (pictures and model as data URIs, the viewer's script inline), so it opens from the
disk, sent by mail or offline, without a server or a network.
"""

from __future__ import annotations

import base64
import html
from importlib import resources
from pathlib import Path

import cv2

from etmvs_cli.io.atomic import write_text_atomic

REPORT_NAME = "report.html"
#: pictures wider than this are scaled down for the page (the files in the workspace stay)
PICTURE_WIDTH = 1440
PICTURES = (("contact_sheet", "Depth maps (image | depth | confidence)"),
            ("cloud_preview", "Fused cloud, from the first view"),
            ("mesh_preview", "Mesh, from the first view"))


def viewer_script() -> str:
    """The model viewer's built script (``vendor/model-viewer-umd.min.js``)."""
    return resources.files("etmvs_cli.report").joinpath("vendor/model-viewer-umd.min.js").read_text(encoding="utf-8")


def _picture_uri(path: Path) -> str | None:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        return None
    if image.shape[1] > PICTURE_WIDTH:
        scale = PICTURE_WIDTH / image.shape[1]
        image = cv2.resize(image, (PICTURE_WIDTH, max(1, round(image.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 88])
    return f"data:image/jpeg;base64,{base64.b64encode(data.tobytes()).decode()}" if ok else None


def _size(num_bytes: int) -> str:
    if num_bytes < 1000:
        return f"{num_bytes} B"
    for unit in ("kB", "MB", "GB"):
        num_bytes /= 1000
        if num_bytes < 1000 or unit == "GB":
            break
    return f"{num_bytes:.1f} {unit}"


def _rows(pairs) -> str:
    return "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>" for k, v in pairs)


def _headline(summary: dict) -> list[tuple[str, str]]:
    rows = []
    if summary.get("images") is not None:
        rows.append(("photos registered", f"{summary.get('registered')} of {summary['images']}"))
    video = summary.get("video")
    if video:
        rows.append(("video", f"{video.get('chosen')} frames chosen of {video.get('decoded')} "
                              f"({video.get('duration_s', 0):.1f} s)"))
    if summary.get("georeference"):
        from etmvs_cli.poses.georeference import describe_frame

        frame = describe_frame(summary["georeference"])[0].removeprefix("frame: ")
        note = summary["georeference"].get("note")
        rows.append(("frame", f"{frame}{f' ({note})' if note else ''}"))
    if summary.get("views") is not None:
        rows.append(("depth maps", f"{summary['views']}"))
    if summary.get("points") is not None:
        rows.append(("fused points", f"{summary['points']:,}"))
    mesh = summary.get("mesh") or {}
    if mesh.get("faces") is not None:
        rows.append(("mesh faces", f"{mesh['faces']:,}"))
    if mesh.get("clean"):
        from etmvs_cli.surface.clean import describe_clean

        rows.append(("mesh clean-up", describe_clean(mesh["clean"])))
    model = summary.get("model") or {}
    if model.get("faces") is not None:
        texture = model.get("texture", {})
        rows.append(("model", f"{model['faces']:,} faces, {model['texture_size']} px texture from "
                              f"{texture.get('views_used')} photos in {texture.get('patches'):,} patches"))
    return rows


def report_html(workspace: str | Path, summary: dict) -> str:
    """The page for ``workspace`` and its ``summary`` (as :mod:`etmvs_cli.reconstruct` writes it)."""
    root = Path(workspace)
    outputs = summary.get("outputs", {})
    seconds = [(stage, f"{value:.1f} s") for stage, value in (summary.get("seconds") or {}).items() if value is not None]
    status = [(stage, record.get("status", "")) for stage, record in summary.get("stages", {}).items()]
    files = []
    for key, relative in outputs.items():
        path = root / relative if relative else None
        if path is not None and path.is_file():
            files.append(f'<tr><th>{html.escape(key)}</th><td><a href="{html.escape(relative)}">'
                         f"{html.escape(relative)}</a></td><td>{_size(path.stat().st_size)}</td></tr>")
    pictures = []
    for key, caption in PICTURES:
        relative = outputs.get(key)
        uri = _picture_uri(root / relative) if relative else None
        if uri:
            pictures.append(f'<figure><img src="{uri}" alt="{html.escape(caption)}">'
                            f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    viewer = "<p>No textured model in this workspace (yet).</p>"
    glb = outputs.get("model_glb")
    if glb and (root / glb).is_file():
        data = base64.b64encode((root / glb).read_bytes()).decode()
        orbit = (summary.get("model") or {}).get("viewer_orbit_degrees")
        start = f' camera-orbit="{orbit[0]}deg {orbit[1]}deg auto"' if orbit else ""
        viewer = (f'<model-viewer id="model" src="data:model/gltf-binary;base64,{data}"{start} camera-controls '
                  'touch-action="pan-y" interaction-prompt="none" shadow-intensity="0" exposure="1" '
                  'alt="The textured model" style="width:100%;height:70vh;max-height:760px;background:#222"></model-viewer>'
                  "<p class=hint>Drag to turn, scroll or pinch to zoom, right-drag to move.</p>")
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>etmvs reconstruction: {html.escape(root.resolve().name)}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 0 auto; max-width: 1500px; padding: 1em; color: #222; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }}
th, td {{ text-align: left; padding: 0.2em 1em 0.2em 0; vertical-align: top; }}
th {{ font-weight: 600; }}
figure {{ margin: 0 0 1.5em; }} img {{ max-width: 100%; }}
figcaption, .hint {{ color: #666; font-size: 0.9em; }}
.columns {{ display: flex; gap: 3em; flex-wrap: wrap; }}
</style>
<script>{viewer_script()}</script>
</head><body>
<h1>{html.escape(root.resolve().name)}</h1>
{viewer}
<div class=columns>
<div><h2>Outcome</h2><table>{_rows(_headline(summary))}</table></div>
<div><h2>Seconds per stage</h2><table>{_rows(seconds)}</table></div>
<div><h2>Stages</h2><table>{_rows(status)}</table></div>
</div>
<h2>Files</h2><table>{''.join(files)}</table>
<h2>Pictures</h2>
{''.join(pictures) or '<p>None yet.</p>'}
</body></html>
"""


def write_report(workspace: str | Path, summary: dict) -> Path:
    """Write ``workspace/report.html`` atomically; returns its path."""
    path = Path(workspace) / REPORT_NAME
    write_text_atomic(path, report_html(workspace, summary))
    return path

