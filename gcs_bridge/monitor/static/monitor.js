// convoy-relay operator monitor: draws /api/map once and /api/state twice a second.
// Self-contained (no libraries, no network beyond this server).
"use strict";
(function () {
  const PALETTE = ["#4cc9f0", "#f72585", "#b5e48c", "#ffd166", "#c77dff", "#90e0ef"];
  const canvas = document.getElementById("map");
  const ctx = canvas.getContext("2d");
  const dbg = (window.monitorDebug = { buildingsDrawn: 0, zonesDrawn: 0, frames: 0, updates: 0, lastState: null, errors: 0 });
  let map = null, state = null;
  let view = { scale: 1, ox: 0, oy: 0, fitted: false };
  const colours = {};

  function colour(id) {
    if (!(id in colours)) colours[id] = PALETTE[Object.keys(colours).length % PALETTE.length];
    return colours[id];
  }
  function esc(s) {
    return String(s == null ? "" : s).replace(/[&<>"']/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;" }[c]));
  }
  // in area / leaves: the monitor's own exact LOS check first (ground truth from the map and
  // the track); the companion's own flag only where there is no check, or where it disagrees
  function areaCell(los, said, good) {
    const tip = ' title="exact LOS + range check by the monitor"';
    if (los != null) {
      let h = "<span" + tip + ">" + yn(los, good) + "</span>";
      if (said != null && said !== los)
        h += ' <span class="tag warn" title="what the companion reports">companion: ' + (said ? "yes" : "no") + "</span>";
      return h;
    }
    if (said != null) return yn(said, good) + ' <span class="small">(companion)</span>';
    return '<span class="small">?</span>';
  }
  function fmtAge(a) { return a == null ? "never" : a < 10 ? a.toFixed(1) + " s" : Math.round(a) + " s"; }
  function yn(v, good) {
    if (v == null) return '<span class="small">?</span>';
    const ok = good ? v : !v;
    return '<span class="' + (ok ? "yes" : "no") + '">' + (v ? "yes" : "no") + "</span>";
  }

  // --- view transform (map metres -> canvas pixels; y up) ---
  function fit() {
    if (!map) return;
    const [x0, y0, x1, y1] = map.bounds;
    const w = canvas.width, h = canvas.height, pad = 20;
    view.scale = Math.min((w - 2 * pad) / (x1 - x0), (h - 2 * pad) / (y1 - y0));
    view.ox = pad + ((w - 2 * pad) - view.scale * (x1 - x0)) / 2 - view.scale * x0;
    view.oy = h - pad - ((h - 2 * pad) - view.scale * (y1 - y0)) / 2 + view.scale * y0;
    view.fitted = true;
  }
  const X = (x) => view.ox + view.scale * x;
  const Y = (y) => view.oy - view.scale * y;
  dbg.toCanvas = (x, y) => [X(x), Y(y), view.scale];  // map m -> canvas px (tests)

  function resize() {
    const r = canvas.getBoundingClientRect();
    canvas.width = Math.max(100, Math.floor(r.width));
    canvas.height = Math.max(100, Math.floor(r.height));
    fit();
    draw();
  }

  // --- drawing ---
  function poly(pts, close) {
    ctx.beginPath();
    pts.forEach((p, i) => (i ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1]))));
    if (close) ctx.closePath();
  }
  function drawBuildings() {
    let n = 0;
    const hmax = Math.max(1, map.max_height_m);
    for (const b of map.buildings) {
      const t = Math.min(1, b.h / hmax);
      const g = Math.round(150 - 90 * t);
      ctx.fillStyle = "rgb(" + g + "," + (g + 6) + "," + (g + 14) + ")";
      ctx.beginPath();
      for (const ring of b.rings) {
        ring.forEach((p, i) => (i ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1]))));
        ctx.closePath();
      }
      ctx.fill("evenodd");
      ctx.strokeStyle = "#0e1115";
      ctx.lineWidth = 0.5;
      ctx.stroke();
      n++;
    }
    dbg.buildingsDrawn = n;
    document.body.dataset.buildings = String(n);
  }
  function marker(x, y, size, fill, shape) {
    ctx.fillStyle = fill;
    ctx.beginPath();
    if (shape === "square") ctx.rect(X(x) - size, Y(y) - size, 2 * size, 2 * size);
    else ctx.arc(X(x), Y(y), size, 0, 2 * Math.PI);
    ctx.fill();
  }
  function drawUav(u) {
    const c = u.stale ? "#777" : colour(u.id);
    if (u.trail.length > 1) {
      ctx.strokeStyle = c; ctx.globalAlpha = 0.5; ctx.lineWidth = 1.5; ctx.setLineDash([]);
      poly(u.trail, false); ctx.stroke(); ctx.globalAlpha = 1;
    }
    if (u.orbit) {
      const [cx, cy, h, r] = u.orbit;
      ctx.strokeStyle = c; ctx.lineWidth = 1.5; ctx.setLineDash([6, 4]);
      ctx.beginPath(); ctx.arc(X(cx), Y(cy), r * view.scale, 0, 2 * Math.PI); ctx.stroke();
      ctx.setLineDash([]);
      marker(cx, cy, 2.5, c);
      ctx.fillStyle = c; ctx.font = "11px system-ui";
      ctx.fillText(Math.round(h) + " m", X(cx) + 4, Y(cy) - 4);
    }
    if (u.plan.length) {
      ctx.strokeStyle = c; ctx.globalAlpha = u.plan_stale ? 0.35 : 0.9; ctx.lineWidth = 1;
      poly(u.plan, false); ctx.stroke();
      for (const p of u.plan) marker(p[0], p[1], 2, c);
      ctx.globalAlpha = 1;
    }
    if (u.position) {
      const [x, y] = u.position, k = u.course_rad == null ? Math.PI / 2 : u.course_rad, s = 9;
      ctx.save(); ctx.translate(X(x), Y(y)); ctx.rotate(-k);
      ctx.fillStyle = c; ctx.beginPath();
      ctx.moveTo(s, 0); ctx.lineTo(-s * 0.7, s * 0.6); ctx.lineTo(-s * 0.4, 0); ctx.lineTo(-s * 0.7, -s * 0.6);
      ctx.closePath(); ctx.fill(); ctx.restore();
      const ia = u.in_area_los != null ? u.in_area_los : u.in_area;
      if (ia != null) {
        ctx.strokeStyle = ia ? "#52d273" : "#ff4d4d"; ctx.lineWidth = 2;
        ctx.beginPath(); ctx.arc(X(x), Y(y), 13, 0, 2 * Math.PI); ctx.stroke();
      }
      ctx.fillStyle = c; ctx.font = "bold 12px system-ui";
      ctx.fillText(u.id + (u.stale ? " (stale)" : ""), X(x) + 14, Y(y) + 4);
    }
  }
  function nodePos(name) {
    if (name === "GCS") return state.gcs.position;
    if (name === "convoy") return state.track && state.track.recent[state.track.recent.length - 1];
    const u = state.uavs.find((v) => v.id === name);
    return u && u.position;
  }
  function drawChain() {
    const ch = state.chain;
    if (!ch || !ch.links) return;
    const onPath = new Set();
    for (let i = 0; i + 1 < ch.path.length; i++) onPath.add(ch.path[i] + "|" + ch.path[i + 1]).add(ch.path[i + 1] + "|" + ch.path[i]);
    for (const [a, b] of ch.links) {
      const p = nodePos(a), q = nodePos(b);
      if (!p || !q) continue;
      const hot = onPath.has(a + "|" + b);
      ctx.strokeStyle = "#52d273"; ctx.globalAlpha = hot ? 0.95 : 0.35; ctx.lineWidth = hot ? 3 : 1;
      ctx.setLineDash(hot ? [] : [2, 3]);
      ctx.beginPath(); ctx.moveTo(X(p[0]), Y(p[1])); ctx.lineTo(X(q[0]), Y(q[1])); ctx.stroke();
    }
    ctx.setLineDash([]); ctx.globalAlpha = 1;
  }
  function drawScale() {
    const steps = [10, 20, 50, 100, 200, 500, 1000];
    const len = steps.find((s) => s * view.scale >= 80) || 1000;
    const x = 12, y = canvas.height - 26, w = len * view.scale;
    ctx.strokeStyle = "#dde3ea"; ctx.lineWidth = 2; ctx.setLineDash([]);
    ctx.beginPath(); ctx.moveTo(x, y - 5); ctx.lineTo(x, y); ctx.lineTo(x + w, y); ctx.lineTo(x + w, y - 5); ctx.stroke();
    ctx.fillStyle = "#dde3ea"; ctx.font = "11px system-ui"; ctx.fillText(len + " m", x + w / 2 - 12, y - 6);
  }
  function draw() {
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.clearRect(0, 0, canvas.width, canvas.height);
    if (!map) return;
    drawBuildings();
    if (!state) return;
    drawChain();
    const t = state.track;
    if (t) {
      const c = t.stale ? "#888" : t.fix_ok ? "#ff9f1c" : "#ff4d4d";
      ctx.strokeStyle = c; ctx.lineWidth = 3; ctx.setLineDash([]);
      if (t.recent.length > 1) { poly(t.recent, false); ctx.stroke(); }
      if (t.planned.length) {
        ctx.lineWidth = 2; ctx.setLineDash([8, 5]);
        poly([t.recent[t.recent.length - 1]].concat(t.planned), false); ctx.stroke(); ctx.setLineDash([]);
      }
      const p = t.recent[t.recent.length - 1];
      marker(p[0], p[1], 6, c, "square");
      ctx.fillStyle = c; ctx.font = "bold 12px system-ui";
      ctx.fillText("convoy" + (t.stale ? " (stale)" : t.fix_ok ? "" : " (fix lost)"), X(p[0]) + 9, Y(p[1]) + 4);
    }
    let nz = 0;
    for (const z of state.no_fly || []) {  // no-fly zones (the companions' --no-fly file)
      nz++;
      // never smaller than 6 px, so a 20 m zone stays visible at the whole-map zoom
      const rz = Math.max(6, z.radius_m * view.scale);
      ctx.beginPath(); ctx.arc(X(z.x_m), Y(z.y_m), rz, 0, 2 * Math.PI);
      ctx.fillStyle = "rgba(230, 40, 40, 0.45)"; ctx.fill();
      ctx.strokeStyle = "#ff3b3b"; ctx.lineWidth = 2.5; ctx.setLineDash([]); ctx.stroke();
      ctx.fillStyle = "#ff8080"; ctx.font = "bold 12px system-ui";
      ctx.fillText("no-fly " + z.name, X(z.x_m) + rz + 4, Y(z.y_m) + 4);
    }
    dbg.zonesDrawn = nz;
    const rp = state.relay_point;
    if (rp) {
      ctx.strokeStyle = rp.stale ? "#777" : "#e9c46a"; ctx.lineWidth = 1.5; ctx.setLineDash([3, 3]);
      ctx.beginPath(); ctx.arc(X(rp.x_m), Y(rp.y_m), rp.radius_m * view.scale, 0, 2 * Math.PI); ctx.stroke();
      ctx.setLineDash([]); marker(rp.x_m, rp.y_m, 4, "#e9c46a");
      ctx.fillStyle = "#e9c46a"; ctx.fillText("relay " + Math.round(rp.height_m) + " m", X(rp.x_m) + 6, Y(rp.y_m) - 6);
    }
    if (state.gcs.position) {
      const [gx, gy] = state.gcs.position;
      if (state.gcs.r_com_max_m) {
        ctx.strokeStyle = "#ffffff"; ctx.globalAlpha = 0.25; ctx.lineWidth = 1; ctx.setLineDash([10, 6]);
        ctx.beginPath(); ctx.arc(X(gx), Y(gy), state.gcs.r_com_max_m * view.scale, 0, 2 * Math.PI); ctx.stroke();
        ctx.setLineDash([]); ctx.globalAlpha = 1;
      }
      marker(gx, gy, 7, state.gcs.alive ? "#ffffff" : "#999", "square");
      ctx.fillStyle = "#fff"; ctx.font = "bold 12px system-ui"; ctx.fillText("GCS", X(gx) + 10, Y(gy) + 4);
    }
    for (const u of state.uavs) drawUav(u);
    drawScale();
    dbg.frames++;
  }

  // --- panel ---
  function render() {
    const s = state;
    const ch = document.getElementById("chain");
    ch.className = "badge big " + s.chain.state;
    ch.textContent = s.chain.state;
    document.getElementById("chainpath").textContent =
      (s.chain.path.length ? s.chain.path.join(" \u2192 ") : s.chain.why) +
      (s.chain.with_relay_point ? " \u00b7 with a relay UAV at the published relay point: " + s.chain.with_relay_point : "");
    const cv = document.getElementById("convoy");
    if (!s.track) cv.innerHTML = "no track yet";
    else {
      const t = s.track;
      cv.innerHTML = '<span class="badge ' + (t.stale ? "unknown" : t.fix_ok ? "ok" : "bad") + '">' +
        (t.stale ? "STALE" : t.fix_ok ? "fix ok" : "FIX LOST") + "</span> #" + t.seq + " &middot; " +
        esc(t.source) + " &middot; " + t.recent.length + " recent, " + t.planned.length + " planned &middot; age " + fmtAge(t.age_s);
    }
    document.getElementById("gcs").innerHTML = "track publisher (alive/gcs): " +
      (s.gcs.alive == null ? "?" : s.gcs.alive ? '<span class="yes">alive</span>' : '<span class="no">gone</span>');
    const tb = document.querySelector("#uavs tbody");
    tb.innerHTML = "";
    for (const u of s.uavs) {
      const tr = document.createElement("tr");
      tr.id = "uav-" + u.id;
      tr.className = u.stale ? "stale" : "";
      const tags = (u.stale ? '<span class="tag stale">STALE</span>' : "") +
        (u.alive === false ? '<span class="tag offline">OFFLINE</span>' : "") +
        (u.in_no_fly ? '<span class="tag nofly">IN NO-FLY ' + esc(u.in_no_fly) + "</span>" : "");
      tr.innerHTML = '<td><span class="sw" style="background:' + colour(u.id) + '"></span>' + esc(u.id) + tags + "</td>" +
        '<td class="state"><span class="badge ' + esc(u.state || "unknown") + '">' + esc(u.state || "no status") + "</span></td>" +
        '<td class="in_area">' + areaCell(u.in_area_los, u.in_area, true) + "</td>" +
        '<td class="leaves">' + areaCell(u.leaves_los, u.leaves_area_in_horizon, false) + "</td>" +
        '<td class="solve">' + (u.solve_ms == null ? "-" : u.solve_ms.toFixed(0) + " ms") + "</td>" +
        '<td class="age">' + fmtAge(u.status_age_s) + "</td>";
      tb.appendChild(tr);
      const d = document.createElement("tr");
      d.className = "detail" + (u.stale ? " stale" : "");
      const fails = Object.entries(u.failures).map(([k, v]) => esc(k) + "=" + v).join(", ");
      const notes = Object.entries(u.notices || {}).map(([k, v]) => esc(k) + "=" + v).join(", ");
      d.innerHTML = '<td colspan="6">' + esc(u.autopilot) + " " + esc(u.mode) +
        (u.reason ? " &middot; " + esc(u.reason) : "") +
        ' &middot; failures: <span class="' + (fails ? "no" : "yes") + '">' + (fails || "none") + "</span>" +
        (notes ? ' &middot; notices: <span class="notice">' + notes + "</span>" : "") +
        (u.zones ? " &middot; zones " + u.zones.flown + (u.zones.gcs_seq ? " (GCS set " + u.zones.gcs_seq + ")" : "") +
          (u.zones.behind ? ' <span class="no">NOT ON GCS SET ' + s.no_fly_gcs_seq + "</span>" : "") : "") + "</td>";
      tb.appendChild(d);
    }
    document.getElementById("uavnotes").textContent = s.uavs.length ? "" : "no companion has reported yet";
    const rp = s.relay_point;
    document.getElementById("relay").innerHTML = rp
      ? "loiter (" + rp.x_m.toFixed(0) + ", " + rp.y_m.toFixed(0) + ") at " + rp.height_m.toFixed(0) + " m, r " +
        rp.radius_m.toFixed(0) + " m &middot; chain covered " + (100 * rp.coverage).toFixed(0) + "% of the route" +
        (rp.stale ? ' <span class="tag stale">STALE</span>' : "") +
        (rp.crosses_no_fly ? ' <span class="no">CIRCLE CROSSES NO-FLY ' + esc(rp.crosses_no_fly) + "</span>" : "") +
        (rp.zone_conflict && !rp.crosses_no_fly ? ' <span class="no">WITHIN THE MARGIN OF ' + esc(rp.zone_conflict) + "</span>" : "") +
        (rp.zones_behind ? ' <span class="no">NOT CHECKED AGAINST GCS SET ' + s.no_fly_gcs_seq + "</span>" : "")
      : "no relay point published";
    const bad = Object.entries(s.bad).map(([k, v]) => k + "=" + v).join(", ");
    const rx = Object.entries(s.received).map(([k, v]) => k + "=" + v).join(", ");
    document.getElementById("counts").textContent = "received: " + (rx || "nothing") + " \u00b7 rejected: " + (bad || "none");
  }

  async function poll() {
    const conn = document.getElementById("conn");
    try {
      const r = await fetch("/api/state", { cache: "no-store" });
      if (!r.ok) {
        let why = "HTTP " + r.status;
        try { why = (await r.json()).error || why; } catch (e) { /* not JSON */ }
        dbg.errors++;
        conn.className = "badge bad"; conn.textContent = "monitor error: " + why;
        setTimeout(poll, 1000);
        return;
      }
      state = await r.json();
      dbg.lastState = state; dbg.updates++;
      conn.className = "badge ok"; conn.textContent = "live";
      render();
      draw();
    } catch (e) {
      dbg.errors++;
      conn.className = "badge bad"; conn.textContent = "monitor server unreachable";
    }
    setTimeout(poll, 500);
  }

  // --- pan / zoom ---
  let drag = null;
  canvas.addEventListener("mousedown", (e) => (drag = [e.clientX, e.clientY]));
  window.addEventListener("mouseup", () => (drag = null));
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    view.ox += e.clientX - drag[0]; view.oy += e.clientY - drag[1]; drag = [e.clientX, e.clientY]; draw();
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    const k = e.deltaY < 0 ? 1.2 : 1 / 1.2, r = canvas.getBoundingClientRect();
    const px = e.clientX - r.left, py = e.clientY - r.top;
    view.ox = px - k * (px - view.ox); view.oy = py - k * (py - view.oy); view.scale *= k; draw();
  }, { passive: false });
  canvas.addEventListener("mousemove", (e) => {
    if (!map) return;
    const r = canvas.getBoundingClientRect();
    const x = (e.clientX - r.left - view.ox) / view.scale, y = (view.oy - (e.clientY - r.top)) / view.scale;
    let txt = "x " + x.toFixed(0) + " m, y " + y.toFixed(0) + " m";
    if (map.origin) {  // spherical local tangent plane: display only, off by about 1 m per km
      const lat0 = map.origin[0] * Math.PI / 180, R = 6378137.0;
      const lat = map.origin[0] + (y / R) * 180 / Math.PI;
      const lon = map.origin[1] + (x / (R * Math.cos(lat0))) * 180 / Math.PI;
      txt += " \u00b7 " + lat.toFixed(6) + ", " + lon.toFixed(6);
    }
    document.getElementById("cursor").textContent = txt;
  });
  canvas.addEventListener("dblclick", () => { fit(); draw(); });
  window.addEventListener("resize", resize);

  fetch("/api/map").then((r) => r.json()).then((m) => { map = m; resize(); poll(); })
    .catch(() => { document.getElementById("conn").textContent = "map not available"; poll(); });
})();
