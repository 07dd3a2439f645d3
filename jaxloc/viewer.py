"""A self-contained HTML 3D view of a localisation run (no network needed to open it).

Map points with their colours, ground-truth cameras (grey) and estimated cameras drawn as
frusta coloured by error (green < 2 cm, yellow < 5 cm, orange < 10 cm, red beyond), like
hloc's viewer. Plain canvas + a few lines of JavaScript: drag to orbit, wheel to zoom,
shift-drag to pan. When drawn, the page sets ``#status`` to ``ready: N points, M cameras``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

_PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>jaxloc: __TITLE__</title>
<style>
 body{margin:0;background:#111;color:#ddd;font:13px sans-serif;overflow:hidden}
 #info{position:absolute;left:10px;top:8px;pointer-events:none}
 #legend span{display:inline-block;width:10px;height:10px;margin:0 4px 0 10px}
</style></head><body>
<canvas id="c"></canvas>
<div id="info"><b>__TITLE__</b> &mdash; drag: orbit, shift-drag: pan, wheel: zoom
<div id="legend">estimated camera error:<span style="background:#2ecc40"></span>&lt;2 cm
<span style="background:#ffdc00"></span>&lt;5 cm<span style="background:#ff851b"></span>&lt;10 cm
<span style="background:#ff4136"></span>more / failed<span style="background:#aaa"></span>ground truth</div>
<div id="status">loading</div></div>
<script>
const DATA = __DATA__;
const cv = document.getElementById('c'), ctx = cv.getContext('2d');
const P = DATA.points, C = DATA.colors, cams = DATA.cameras;
let cx=0, cy=0, cz=0; for (let i=0;i<P.length;i+=3){cx+=P[i];cy+=P[i+1];cz+=P[i+2];}
const n = Math.max(P.length/3,1); cx/=n; cy/=n; cz/=n;
let rad = 1; for (let i=0;i<P.length;i+=3){rad=Math.max(rad,Math.hypot(P[i]-cx,P[i+1]-cy,P[i+2]-cz));}
let yaw=0.6, pitch=-0.5, dist=2.2*rad, panx=0, pany=0;
function view(x,y,z){ // world -> camera (y up on screen), orbit around the centre
  x-=cx; y-=cy; z-=cz;
  const c1=Math.cos(yaw), s1=Math.sin(yaw), c2=Math.cos(pitch), s2=Math.sin(pitch);
  let X=c1*x+s1*z, Z=-s1*x+c1*z, Y=-y;            // datasets use y down: flip for display
  let Y2=c2*Y-s2*Z, Z2=s2*Y+c2*Z;
  return [X+panx, Y2+pany, Z2+dist];
}
function proj(v){ const f=0.9*Math.min(cv.width,cv.height); return [cv.width/2+f*v[0]/v[2], cv.height/2-f*v[1]/v[2]]; }
function draw(){
  cv.width=window.innerWidth; cv.height=window.innerHeight;
  ctx.fillStyle='#111'; ctx.fillRect(0,0,cv.width,cv.height);
  const order=[], vs=new Float32Array(P.length);
  for (let i=0;i<P.length/3;i++){ const v=view(P[3*i],P[3*i+1],P[3*i+2]); vs[3*i]=v[0];vs[3*i+1]=v[1];vs[3*i+2]=v[2]; if(v[2]>0.01) order.push(i); }
  order.sort((a,b)=>vs[3*b+2]-vs[3*a+2]);
  for (const i of order){ const p=proj([vs[3*i],vs[3*i+1],vs[3*i+2]]);
    ctx.fillStyle='rgb('+C[3*i]+','+C[3*i+1]+','+C[3*i+2]+')'; ctx.fillRect(p[0],p[1],2,2); }
  for (const cam of cams){ ctx.strokeStyle=cam.color; ctx.lineWidth=cam.gt?1:1.6;
    const L=cam.lines; for (let k=0;k<L.length;k+=6){ const a=view(L[k],L[k+1],L[k+2]), b=view(L[k+3],L[k+4],L[k+5]);
      if(a[2]<=0.01||b[2]<=0.01) continue; const pa=proj(a), pb=proj(b);
      ctx.beginPath(); ctx.moveTo(pa[0],pa[1]); ctx.lineTo(pb[0],pb[1]); ctx.stroke(); } }
  document.getElementById('status').textContent='ready: '+(P.length/3)+' points, '+cams.length+' cameras';
}
let drag=null;
cv.onmousedown=e=>{drag=[e.clientX,e.clientY,e.shiftKey];};
window.onmouseup=()=>{drag=null;};
window.onmousemove=e=>{ if(!drag) return; const dx=e.clientX-drag[0], dy=e.clientY-drag[1];
  if(drag[2]){panx+=dx*dist/800; pany-=dy*dist/800;} else {yaw+=dx*0.01; pitch+=dy*0.01;}
  drag=[e.clientX,e.clientY,drag[2]]; draw(); };
cv.onwheel=e=>{ dist*=Math.exp(e.deltaY*0.001); e.preventDefault(); draw(); };
window.onresize=draw; draw();
</script></body></html>
"""


def _error_colour(t_err_m: float | None) -> str:
    if t_err_m is None or not np.isfinite(t_err_m):
        return "#ff4136"
    return "#2ecc40" if t_err_m < 0.02 else "#ffdc00" if t_err_m < 0.05 else "#ff851b" if t_err_m < 0.10 else "#ff4136"


def frustum_lines(T_world_cam: np.ndarray, size: float) -> list[float]:
    """Line segments (flat list of 6 numbers each) of a camera frustum in world coordinates."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    corners_cam = np.array([[-1, -0.6, 1.2], [1, -0.6, 1.2], [1, 0.6, 1.2], [-1, 0.6, 1.2]]) * size
    o = T[:3, 3]
    c = corners_cam @ T[:3, :3].T + o
    segs = [(o, c[i]) for i in range(4)] + [(c[i], c[(i + 1) % 4]) for i in range(4)]
    return [round(float(x), 4) for a, b in segs for x in (*a, *b)]


def write_viewer(path: Path, xyz_world: np.ndarray, rgb: np.ndarray, cameras: list[dict],
                 title: str = "localisation", max_points: int = 30000, seed: int = 0) -> None:
    """Write the HTML view.

    Args:
        xyz_world: (P, 3) map points; rgb: (P, 3) colours in [0, 1]; subsampled to max_points.
        cameras: dicts with ``T_world_cam_gt`` (4, 4), ``T_world_cam_est`` (4, 4) or None, and
            ``t_err_m`` (float or None).
    """
    xyz = np.asarray(xyz_world, dtype=np.float64)
    col = np.asarray(rgb, dtype=np.float64)
    if len(xyz) > max_points:
        keep = np.random.default_rng(seed).choice(len(xyz), max_points, replace=False)
        xyz, col = xyz[keep], col[keep]
    extent = float(np.ptp(xyz, axis=0).max()) if len(xyz) else 1.0
    size = 0.03 * max(extent, 1e-3)
    cams = []
    for cam in cameras:
        cams.append({"gt": True, "color": "#aaaaaa", "lines": frustum_lines(cam["T_world_cam_gt"], size)})
        if cam.get("T_world_cam_est") is not None:
            cams.append({"gt": False, "color": _error_colour(cam.get("t_err_m")),
                         "lines": frustum_lines(cam["T_world_cam_est"], size)})
    data = {"points": [round(float(x), 4) for x in xyz.ravel()],
            "colors": [int(x) for x in np.clip(col * 255, 0, 255).astype(np.uint8).ravel()],
            "cameras": cams}
    html = _PAGE.replace("__TITLE__", title).replace("__DATA__", json.dumps(data, separators=(",", ":")))
    Path(path).write_text(html)
