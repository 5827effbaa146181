"""``kvd perception label``: a minimal local web page to label frames (tip click, vessel mask
painting starting from the FR-UNet prediction).

FastAPI serves the frames of one folder and a single page; the browser does the drawing on
a canvas. Saving writes ``DIR/masks/STEM.png`` (vessel 255) and ``DIR/labels/STEM.txt``
(one YOLO box centred on the tip), the formats ``train-seg`` / ``train-tip`` import. Written
by hand because the labelling tools that do this (CVAT, Label Studio) are servers with
databases: too heavy for "ten frames in a few minutes" (docs/perception_adaptation.md says
how to use them instead).
"""

# No `from __future__ import annotations`: FastAPI reads the request model from the
# annotation of a function defined inside create_app, which must be a real class.
import base64
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

#: Box side when the frames' scale is unknown: 4 mm at the sim camera's ~0.107 mm/px.
FALLBACK_BOX_PX = 37.0


@dataclass(frozen=True)
class LabelAppConfig:
    """What the labelling page serves.

    Attributes:
        folder: Folder of frames (``kvd bench record`` output or any images).
        seg_weights: FR-UNet weights for the first mask (None: the shipped ones).
        box_mm: Side of the tip box written to the YOLO file, mm.
        mm_per_px: Frame scale; None: from ``folder/manifest.json`` (else a 37 px box).
    """

    folder: Path
    seg_weights: Path | None = None
    box_mm: float = 4.0
    mm_per_px: float | None = None

    def __post_init__(self) -> None:
        from kvd.perception.labels import list_images

        list_images(self.folder)  # raises FileNotFoundError naming the folder
        if not self.box_mm > 0:
            raise ValueError(f"LabelAppConfig.box_mm must be > 0, got {self.box_mm}")
        if self.mm_per_px is not None and not self.mm_per_px > 0:
            raise ValueError(f"LabelAppConfig.mm_per_px must be > 0, got {self.mm_per_px}")

    @property
    def box_px(self) -> float:
        """Tip box side in px."""
        from kvd.perception.labels import folder_mm_per_px

        mm = folder_mm_per_px(self.folder, self.mm_per_px)
        return FALLBACK_BOX_PX if mm is None else self.box_mm / mm


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError("cannot encode PNG")
    return buf.tobytes()


def create_app(config: LabelAppConfig, segmenter: Any = None) -> Any:
    """The FastAPI app (tests drive it with ``fastapi.testclient.TestClient``).

    Args:
        config: Folder and settings.
        segmenter: Anything with ``segment(frame) -> bool mask``; None builds the FR-UNet of
            ``config.seg_weights`` on first use.
    """
    try:
        from fastapi import FastAPI, HTTPException
        from fastapi.responses import HTMLResponse, Response
    except ModuleNotFoundError as exc:
        raise ImportError(
            "the labelling page needs FastAPI: pip install 'kvd[label]' (or: pip install "
            "fastapi uvicorn)"
        ) from exc
    from pydantic import BaseModel

    from kvd.perception.labels import (
        list_images,
        read_mono,
        read_png_mask,
        read_yolo,
        write_png_mask,
        write_yolo,
    )

    folder = Path(config.folder)
    masks_dir, labels_dir = folder / "masks", folder / "labels"
    state: dict[str, Any] = {"segmenter": segmenter, "predicted": {}}
    app = FastAPI(title="kvd label")

    class Label(BaseModel):
        mask_png: str | None = None  # base64 PNG (data URL or bare), any non-zero = vessel
        tip_px: list[float] | None = None

    def image_path(name: str) -> Path:
        images = list_images(folder)
        stem = Path(name).stem
        if stem not in images or images[stem].name != name:
            raise HTTPException(404, f"no frame {name!r} in {folder}")
        return images[stem]

    def current_mask(path: Path) -> np.ndarray:
        saved = masks_dir / f"{path.stem}.png"
        if saved.is_file():
            return read_png_mask(saved)
        if path.name not in state["predicted"]:
            if state["segmenter"] is None:
                from kvd.perception.segmentation import VesselSegmenter

                state["segmenter"] = VesselSegmenter(config.seg_weights)
            state["predicted"][path.name] = np.asarray(
                state["segmenter"].segment(read_mono(path)), bool
            )
        return state["predicted"][path.name]

    @app.get("/", response_class=HTMLResponse)
    def page() -> str:
        return PAGE

    @app.get("/api/frames")
    def frames() -> list[dict[str, Any]]:
        out = []
        for stem, p in list_images(folder).items():
            out.append(
                {
                    "name": p.name,
                    "mask_saved": (masks_dir / f"{stem}.png").is_file(),
                    "tip_saved": (labels_dir / f"{stem}.txt").is_file(),
                }
            )
        return out

    @app.get("/api/frame/{name}")
    def frame(name: str) -> Response:
        return Response(_png(read_mono(image_path(name))), media_type="image/png")

    @app.get("/api/mask/{name}")
    def mask(name: str) -> Response:
        m = current_mask(image_path(name))
        return Response(_png(m.astype(np.uint8) * 255), media_type="image/png")

    @app.get("/api/tip/{name}")
    def tip(name: str) -> dict[str, Any]:
        path = image_path(name)
        f = labels_dir / f"{path.stem}.txt"
        if not f.is_file():
            return {"tip_px": None}
        from PIL import Image

        with Image.open(path) as im:
            size = im.size
        shapes = read_yolo(f, (int(size[0]), int(size[1]))).shapes
        if not shapes:
            return {"tip_px": None}
        return {"tip_px": np.asarray(shapes[0].points).mean(axis=0).tolist()}

    @app.post("/api/label/{name}")
    def save(name: str, label: Label) -> dict[str, Any]:
        path = image_path(name)
        frame_img = read_mono(path)
        h, w = frame_img.shape
        written = []
        if label.mask_png is not None:
            data = label.mask_png.split(",", 1)[-1]
            try:
                raw = np.frombuffer(base64.b64decode(data), np.uint8)
            except ValueError as exc:
                raise HTTPException(400, "mask_png is not base64") from exc
            img = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED)
            if img is None:
                raise HTTPException(400, "mask_png is not a PNG image")
            if img.ndim == 3:  # the canvas: painted pixels are opaque
                img = img[..., 3] if img.shape[2] == 4 else img.max(axis=2)
            if img.shape[:2] != (h, w):
                raise HTTPException(
                    400, f"mask is {img.shape[1]}x{img.shape[0]} px, the frame {w}x{h}"
                )
            written.append(str(write_png_mask(img > 127, masks_dir / f"{path.stem}.png")))
            state["predicted"].pop(path.name, None)
        if label.tip_px is not None:
            x, y = (float(v) for v in label.tip_px)
            if not (0 <= x <= w and 0 <= y <= h):
                raise HTTPException(400, f"tip ({x:.1f}, {y:.1f}) is outside the {w}x{h} frame")
            half = config.box_px / 2
            box = np.array(
                [[max(0.0, x - half), max(0.0, y - half)], [min(w, x + half), min(h, y + half)]]
            )
            written.append(str(write_yolo(labels_dir / f"{path.stem}.txt", [box], (w, h))))
        return {"written": written}

    return app


def serve(
    config: LabelAppConfig, host: str = "127.0.0.1", port: int = 8765, open_browser: bool = True
) -> int:
    """Run the page until Ctrl-C."""
    import threading
    import webbrowser

    try:
        import uvicorn
    except ModuleNotFoundError:
        print(
            "the labelling page needs uvicorn: pip install 'kvd[label]' (or: pip install uvicorn)"
        )
        return 2
    app = create_app(config)
    url = f"http://{host}:{port}/"
    print(f"labelling {config.folder} at {url} (Ctrl-C to stop)")
    if open_browser:
        threading.Timer(1.0, lambda: webbrowser.open(url)).start()
    uvicorn.run(app, host=host, port=port, log_level="warning")
    return 0


PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>kvd label</title>
<style>
body{font:14px sans-serif;margin:0;background:#222;color:#ddd}
#bar{padding:6px;background:#333;position:sticky;top:0}
button{margin-right:4px} #wrap{position:relative;display:inline-block}
canvas{position:absolute;left:0;top:0} #img{position:relative}
.saved{color:#8f8}
</style></head><body>
<div id="bar">
 <button id="prev">&lt; prev (a)</button><button id="next">next (d) &gt;</button>
 <button id="save">save (s)</button>
 mode: <select id="mode"><option value="paint">paint vessel</option><option value="tip">click tip (t)</option></select>
 brush <input id="brush" type="range" min="2" max="80" value="20">
 <span id="info"></span>
 <div>Left drag: paint, right drag: erase, t: tip mode, p: paint mode. The mask starts from FR-UNet.</div>
</div>
<div id="wrap"><canvas id="img"></canvas><canvas id="mask"></canvas><canvas id="tip"></canvas></div>
<script>
let frames=[],k=0,tip=null,scale=1,drawing=0;
const ci=document.getElementById('img'),cm=document.getElementById('mask'),ct=document.getElementById('tip');
const xi=ci.getContext('2d'),xm=cm.getContext('2d'),xt=ct.getContext('2d');
const full=document.createElement('canvas'),xf=full.getContext('2d');
function load(src){return new Promise(r=>{const im=new Image();im.onload=()=>r(im);im.src=src+'?t='+Date.now();});}
async function show(){
 const f=frames[k];const [im,mk,tp]=await Promise.all([load('/api/frame/'+f.name),load('/api/mask/'+f.name),fetch('/api/tip/'+f.name).then(r=>r.json())]);
 scale=Math.min(1,(window.innerWidth-20)/im.width);
 for(const c of [ci,cm,ct]){c.width=im.width*scale;c.height=im.height*scale;}
 document.getElementById('wrap').style.height=ci.height+'px';
 xi.drawImage(im,0,0,ci.width,ci.height);
 full.width=im.width;full.height=im.height;xf.clearRect(0,0,full.width,full.height);
 xf.drawImage(mk,0,0);const d=xf.getImageData(0,0,full.width,full.height);
 for(let i=0;i<d.data.length;i+=4){const on=d.data[i]>127;d.data[i]=255;d.data[i+1]=0;d.data[i+2]=0;d.data[i+3]=on?255:0;}
 xf.putImageData(d,0,0);tip=tp.tip_px;redraw();
 document.getElementById('info').innerHTML=(k+1)+'/'+frames.length+' '+f.name+(f.mask_saved?' <span class=saved>mask saved</span>':'')+(f.tip_saved?' <span class=saved>tip saved</span>':'');
}
function redraw(){xm.clearRect(0,0,cm.width,cm.height);xm.globalAlpha=0.35;xm.drawImage(full,0,0,cm.width,cm.height);xm.globalAlpha=1;
 xt.clearRect(0,0,ct.width,ct.height);if(tip){const x=tip[0]*scale,y=tip[1]*scale;xt.strokeStyle='#0f0';xt.lineWidth=2;xt.beginPath();xt.moveTo(x-12,y);xt.lineTo(x+12,y);xt.moveTo(x,y-12);xt.lineTo(x,y+12);xt.stroke();}}
function pos(e){const r=ct.getBoundingClientRect();return [(e.clientX-r.left)/scale,(e.clientY-r.top)/scale];}
function dab(e){const [x,y]=pos(e);const b=+document.getElementById('brush').value;
 xf.globalCompositeOperation=drawing==1?'source-over':'destination-out';xf.fillStyle='rgba(255,0,0,1)';
 xf.beginPath();xf.arc(x,y,b,0,2*Math.PI);xf.fill();xf.globalCompositeOperation='source-over';redraw();}
ct.addEventListener('contextmenu',e=>e.preventDefault());
ct.addEventListener('mousedown',e=>{if(document.getElementById('mode').value=='tip'){tip=pos(e);redraw();return;}drawing=e.button==2?2:1;dab(e);});
ct.addEventListener('mousemove',e=>{if(drawing)dab(e);});
window.addEventListener('mouseup',()=>{drawing=0;});
async function save(){const f=frames[k];const r=await fetch('/api/label/'+f.name,{method:'POST',headers:{'Content-Type':'application/json'},
 body:JSON.stringify({mask_png:full.toDataURL('image/png'),tip_px:tip})});
 if(!r.ok){alert(await r.text());return;}f.mask_saved=true;f.tip_saved=!!tip||f.tip_saved;show();}
document.getElementById('save').onclick=save;
document.getElementById('prev').onclick=()=>{k=(k+frames.length-1)%frames.length;show();};
document.getElementById('next').onclick=()=>{k=(k+1)%frames.length;show();};
window.addEventListener('keydown',e=>{const m=document.getElementById('mode');
 if(e.key=='s')save();else if(e.key=='d')document.getElementById('next').click();else if(e.key=='a')document.getElementById('prev').click();
 else if(e.key=='t')m.value='tip';else if(e.key=='p')m.value='paint';});
fetch('/api/frames').then(r=>r.json()).then(f=>{frames=f;show();});
</script></body></html>
"""
