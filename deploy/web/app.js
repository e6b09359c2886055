// The page of `iga serve`: plain JavaScript on the server's JSON API (POST /v1/act, GET /v1/frame,
// GET /v1/health), no build step and nothing from outside the server. It only shows what the
// controller would do; nothing here sends an action to a robot.
"use strict";

const $ = (id) => document.getElementById(id);
const TOKEN_KEY = "iga-serve-token";
let token = sessionStorage.getItem(TOKEN_KEY) || "";
let input = null; // {rgb_png, depth_png, camera, url}: what the next POST /v1/act sends
let last = null; // the last reply, for redrawing when the image changes

// --- geometry shared with deploy/overlay.py ----------------------------------------------------

// Half up, as overlay.py's _pt: both land on the same pixel.
const px = (x) => Math.floor(x + 0.5);
const pt = (p) => [px(p[0]), px(p[1])];

// deploy/overlay.py jaw_pixels, line for line: the jaw axis, a plate across each end, the grasp point.
function jawPixels(g) {
  const p = g.point, d = g.jaw_dir, half = g.jaw_len_px / 2.0;
  const a = [p[0] - d[0] * half, p[1] - d[1] * half], b = [p[0] + d[0] * half, p[1] + d[1] * half];
  const s = Math.max(half * 0.35, 4.0), n = [-d[1] * s, d[0] * s];
  const plate = (e) => [pt([e[0] - n[0], e[1] - n[1]]), pt([e[0] + n[0], e[1] + n[1]])];
  return { axis: [pt(a), pt(b)], plates: [plate(a), plate(b)], point: pt(p) };
}

// --- the server ------------------------------------------------------------------------------

async function api(path, body) {
  const headers = { "Content-Type": "application/json" };
  if (token) headers.Authorization = "Bearer " + token;
  const r = await fetch(path, body === undefined ? { headers } : { method: "POST", headers, body: JSON.stringify(body) });
  const data = await r.json().catch(() => ({ error: `HTTP ${r.status} with a body that is not JSON` }));
  if (r.status === 401) {
    showLogin(token ? "That token was refused. Enter the server's token." : "This server needs its bearer token (the contents of its --token-file).");
    throw new Error("unauthorised");
  }
  return { status: r.status, data, retryAfter: r.headers.get("Retry-After") };
}

function showLogin(why) {
  $("app").hidden = true;
  $("login").hidden = false;
  $("login-why").textContent = why;
  $("token").focus();
}

async function start() {
  let h;
  try {
    h = await api("/v1/health");
  } catch (e) {
    return; // the login prompt is up
  }
  $("login").hidden = true;
  $("app").hidden = false;
  $("bundle").textContent = `bundle ${h.data.bundle} (step ${h.data.step})`;
  $("frame-btn").disabled = !h.data.source;
  $("frame-why").textContent = h.data.source ? "" : "(no camera: the server was started without --source)";
  $("instruction").focus();
}

// --- input -----------------------------------------------------------------------------------

const b64 = (dataUrl) => dataUrl.slice(dataUrl.indexOf(",") + 1);
const readAs = (file, how) => new Promise((ok, fail) => {
  const r = new FileReader();
  r.onload = () => ok(r.result);
  r.onerror = () => fail(r.error);
  r[how](file);
});

async function useFrame() {
  const r = await api("/v1/frame");
  if (r.status !== 200) return say("refused", `No frame: ${r.data.error}`);
  const f = r.data;
  await setInput({ rgb_png: f.rgb_png, depth_png: f.depth_png, camera: f.camera, url: "data:image/png;base64," + f.rgb_png },
                 `Camera frame ${f.name}${f.depth_png ? " with depth" : ""}.`);
}

async function useFiles() {
  const rgb = $("rgb-file").files[0];
  if (!rgb) return;
  const depth = $("depth-file").files[0], cam = $("camera-file").files[0];
  const url = await readAs(rgb, "readAsDataURL");
  let camera = null;
  if (cam) {
    try {
      camera = JSON.parse(await readAs(cam, "readAsText"));
    } catch (e) {
      return say("refused", `Camera JSON ${cam.name}: not valid JSON (${e.message})`);
    }
  }
  const depthPng = depth ? b64(await readAs(depth, "readAsDataURL")) : null;
  await setInput({ rgb_png: b64(url), depth_png: depthPng, camera, url },
                 `Uploaded ${rgb.name}${depth ? " with depth " + depth.name : ""}${cam ? " and camera " + cam.name : ""}.`);
}

async function setInput(next, words) {
  input = next;
  last = null;
  const img = await loadImage(next.url);
  for (const id of ["image", "heat", "action"]) {
    $(id).width = img.naturalWidth;
    $(id).height = img.naturalHeight;
  }
  $("image").getContext("2d").drawImage(img, 0, 0);
  $("input-state").textContent = words;
}

const loadImage = (url) => new Promise((ok, fail) => {
  const img = new Image();
  img.onload = () => ok(img);
  img.onerror = () => fail(new Error("the image could not be decoded"));
  img.src = url;
});

// --- one dry-run step --------------------------------------------------------------------------

async function plan(ev) {
  ev.preventDefault();
  const t0 = performance.now();
  if (!input) return say("refused", "Choose an input first: the camera frame or an uploaded image.");
  const body = { rgb_png: input.rgb_png, instruction: $("instruction").value, include: ["affordance", "parsed"] };
  if (input.depth_png) body.depth_png = input.depth_png;
  if (input.camera) body.camera = input.camera;
  say("", "Planning...");
  $("go").disabled = true;
  let r;
  try {
    r = await api("/v1/act", body);
  } catch (e) {
    return;
  } finally {
    $("go").disabled = false;
  }
  await show(r, t0);
}

const EXIT_WORDS = { 2: "the request", 10: "the image", 11: "the depth image", 12: "the instruction", 13: "the camera", 14: "the planner" };

async function show(r, t0) {
  const d = r.data;
  last = d;
  showParsed(d.parsed);
  if (r.status === 200) say("ok", "Safe: the action passed every safety check. Dry run: it was not sent to a robot.");
  else if (r.status === 409) say("refused", `Refused for safety: ${d.error}`);
  else if (r.status === 503) say("refused", `The server is busy; try again in ${r.retryAfter || "a few"} s.`);
  else say("refused", `Refused: a problem with ${EXIT_WORDS[d.exit_code] || "the request"}: ${d.error}`);
  const { affordance, parsed, ...reply } = d; // the page's extras are not part of action.json
  $("json").value = JSON.stringify(reply, null, 2);
  showTimings(d.timings_ms, performance.now() - t0);
  await drawHeat(d.affordance);
  drawAction(d);
  // The heatmap is on screen at the next frame: that is the figure benchmarks/page_latency.py reads.
  requestAnimationFrame(() => {
    window.igaPage.drawnMs = performance.now() - t0;
    window.igaPage.drawn += 1;
  });
}

function showParsed(p) {
  $("p-intent").textContent = p ? `${p.intent}${p.verb ? ` (verb "${p.verb}")` : ""}` : "-";
  $("p-target").textContent = p && p.target ? p.target : "-";
  $("p-part").textContent = p ? p.part || "not named (the map decides)" : "-";
  $("p-goal").textContent = p ? p.goal || (p.direction ? `direction "${p.direction}"` : "none") : "-";
}

function showTimings(ms, roundTrip) {
  const rows = Object.entries(ms || {});
  rows.push(["page: round trip", roundTrip]);
  $("timings").tBodies[0].replaceChildren(...rows.map(([k, v]) => {
    const tr = document.createElement("tr");
    const th = document.createElement("th"), td = document.createElement("td");
    th.scope = "row";
    th.textContent = k;
    td.textContent = Number(v).toFixed(1);
    tr.append(th, td);
    return tr;
  }));
}

function say(kind, words) {
  $("verdict").className = kind;
  $("verdict").textContent = words;
}

// --- drawing ---------------------------------------------------------------------------------

// The map as the server sends it: overlay.py's heat layer (its colours, and its opacity as alpha),
// so the page colours a map as --overlay does. The opacity slider scales the whole layer.
async function drawHeat(aff) {
  const heat = $("heat"), ctx = heat.getContext("2d");
  ctx.clearRect(0, 0, heat.width, heat.height);
  window.igaPage.peak = null;
  if (!aff) return;
  const img = await loadImage("data:image/png;base64," + aff.png);
  ctx.drawImage(img, 0, 0, heat.width, heat.height);
  window.igaPage.peak = [aff.peak_px[0] * heat.width / aff.width, aff.peak_px[1] * heat.height / aff.height];
}

const JAW = "#0ff"; // overlay.py's JAW_BGR: cyan, which the map's colours (turbo) leave to its faint values

function drawAction(d) {
  const c = $("action"), ctx = c.getContext("2d");
  ctx.clearRect(0, 0, c.width, c.height);
  const thick = Math.max(2, Math.round(Math.min(c.width, c.height) / 160));
  const line = (a, b, colour, w) => {
    ctx.strokeStyle = colour; ctx.lineWidth = w;
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
  };
  const dot = (p, r, colour, fill) => {
    ctx.beginPath(); ctx.arc(p[0], p[1], r, 0, 2 * Math.PI);
    if (fill) { ctx.fillStyle = colour; ctx.fill(); } else { ctx.strokeStyle = colour; ctx.lineWidth = Math.max(1, thick >> 1); ctx.stroke(); }
  };
  if (!d.action) { // a refusal: ring the map's peak, where the model looked
    if (window.igaPage.peak) dot(window.igaPage.peak, 3 * thick, "#fff", false);
    $("action-words").textContent = "";
    return;
  }
  const box = d.target && d.target.rotated_box_px;
  if (box) {
    ctx.strokeStyle = "#fff"; ctx.lineWidth = Math.max(1, thick >> 1);
    ctx.beginPath(); box.forEach((p, i) => (i ? ctx.lineTo(p[0], p[1]) : ctx.moveTo(p[0], p[1]))); ctx.closePath(); ctx.stroke();
  }
  const a = d.action, g = d.overlay;
  const chosen = d.target ? ` Target: ${d.target.category || "the map's peak region"} (${d.target.chosen_by}).` : "";
  if (a.primitive === "grasp") {
    const jaw = jawPixels(g);
    for (const [colour, w] of [["#000", thick + 2], [JAW, thick]]) for (const [s, e] of [jaw.axis, ...jaw.plates]) line(s, e, colour, w);
    dot(jaw.point, thick + 3, "#000", true);
    dot(jaw.point, thick + 1, "#fff", true);
    const width = a.opening_m !== undefined ? `opening ${(a.opening_m * 100).toFixed(1)} cm`
      : `object width ${((a.width_m ?? a.width_m_estimate) * 100).toFixed(1)} cm`;
    $("action-words").textContent = `Grasp at the white dot, jaws along the cyan line; ${width} (${a.rule || d.grasp_rule} rule).${chosen}`;
  } else {
    const s = g.start, e = g.end, ang = Math.atan2(e[1] - s[1], e[0] - s[0]);
    const tip = 0.2 * Math.hypot(e[0] - s[0], e[1] - s[1]);
    for (const [colour, w] of [["#000", thick + 3], [JAW, thick + 1]]) {
      line(s, e, colour, w);
      for (const k of [-1, 1]) line(e, [e[0] - tip * Math.cos(ang + k * 0.5), e[1] - tip * Math.sin(ang + k * 0.5)], colour, w);
    }
    dot(s, thick + 2, "#fff", true);
    if (g.contact) dot(g.contact, thick + 2, "#fff", false);
    const cm = 100 * (a.frame === "base" ? a.length : a.length_m);
    $("action-words").textContent = `Push: the fingers come down at the white dot${g.contact ? ", meet the object at the white ring" : ""} and move ${cm.toFixed(0)} cm along the cyan arrow.${chosen}`;
  }
}

// --- wiring ----------------------------------------------------------------------------------

window.igaPage = { jawPixels, drawn: 0, drawnMs: null, peak: null };

document.addEventListener("DOMContentLoaded", () => {
  $("login").addEventListener("submit", (ev) => {
    ev.preventDefault();
    token = $("token").value.trim();
    sessionStorage.setItem(TOKEN_KEY, token);
    start();
  });
  $("ask").addEventListener("submit", plan);
  $("frame-btn").addEventListener("click", () => useFrame().catch((e) => say("refused", e.message)));
  for (const id of ["rgb-file", "depth-file", "camera-file"]) $(id).addEventListener("change", () => useFiles().catch((e) => say("refused", e.message)));
  $("opacity").addEventListener("input", () => { $("heat").style.opacity = $("opacity").value; });
  $("copy").addEventListener("click", async () => {
    $("json").select();
    try {
      await navigator.clipboard.writeText($("json").value);
    } catch (e) {
      document.execCommand("copy"); // plain http off localhost has no clipboard API
    }
    $("copied").textContent = "Copied.";
  });
  start();
});
