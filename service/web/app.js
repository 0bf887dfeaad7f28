// fzascan kiosk page: the last decoded code, new/repeat state, distance, a preview of the
// reconstruction and the focus curve; reconnects by itself and resumes with ?after=<last id>,
// so no result is missed across a reconnect. No build step, no external resources.
"use strict";
(function () {
  const params = new URLSearchParams(location.hash.slice(1));
  const token = params.get("token");  // kiosk URL: /#token=... when the service needs one
  const headers = token ? { Authorization: "Bearer " + token } : {};
  const $ = (id) => document.getElementById(id);
  let lastId = Number(sessionStorage.getItem("fzascan-last-id") || 0);
  let retry = 500;

  function setConn(state, text) {
    const el = $("conn");
    el.className = "conn conn-" + state;
    el.textContent = text;
  }

  async function refreshPreview() {
    try {
      const r = await fetch("frames/latest.png?stage=recon&t=" + Date.now(), { headers });
      if (r.ok) {
        const url = URL.createObjectURL(await r.blob());
        const img = $("recon");
        const old = img.src;
        img.src = url;
        if (old.startsWith("blob:")) URL.revokeObjectURL(old);
      }
    } catch (e) { /* the next result retries */ }
  }

  function drawFocus(curve, found) {
    const c = $("focus"), g = c.getContext("2d");
    g.fillStyle = "#000"; g.fillRect(0, 0, c.width, c.height);
    if (!curve || !curve.distance_mm || curve.distance_mm.length < 2) return;
    const xs = curve.distance_mm, ys = curve.score;
    const x0 = Math.min(...xs), x1 = Math.max(...xs);
    const y0 = Math.min(...ys), y1 = Math.max(...ys);
    const px = (x) => 10 + (c.width - 20) * (x - x0) / ((x1 - x0) || 1);
    const py = (y) => c.height - 10 - (c.height - 20) * (y - y0) / ((y1 - y0) || 1);
    g.strokeStyle = "#4aa3ff"; g.lineWidth = 2; g.beginPath();
    xs.forEach((x, i) => (i ? g.lineTo(px(x), py(ys[i])) : g.moveTo(px(x), py(ys[i]))));
    g.stroke();
    g.strokeStyle = "#e05252"; g.beginPath(); g.moveTo(px(found), 0); g.lineTo(px(found), c.height); g.stroke();
    g.fillStyle = "#8a96a3"; g.font = "12px sans-serif";
    g.fillText(x0.toFixed(0) + " mm", 10, c.height - 2); g.fillText(x1.toFixed(0) + " mm", c.width - 50, c.height - 2);
  }

  function show(result) {
    if (result.id) {
      lastId = Math.max(lastId, result.id);
      sessionStorage.setItem("fzascan-last-id", String(lastId));
    }
    $("result-id").textContent = result.id ?? "—";
    $("distance").textContent = result.distance_mm.toFixed(0) + " mm";
    $("scan-ms").textContent = result.timings_ms.total.toFixed(0) + " ms";
    // the code presented at the kiosk, not a poster behind it (FZASCAN_ZONE_MM)
    const shown = result.codes.filter((c) => c.in_zone !== false);
    if (shown.length) {
      const code = shown[0];
      $("payload").textContent = code.text;
      $("decoder").textContent = code.decoder;
      const st = $("state");
      st.textContent = code.new ? "new" : "repeat";
      st.className = "state state-" + (code.new ? "new" : "repeat");
    }
    drawFocus(result.focus && result.focus.curve, result.distance_mm);
    refreshPreview();
  }

  function base64url(text) {
    const bytes = new TextEncoder().encode(text);
    let bin = "";
    bytes.forEach((b) => { bin += String.fromCharCode(b); });
    return btoa(bin).replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");
  }

  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const url = proto + "//" + location.host + "/ws/results?after=" + lastId;
    // the token travels as a subprotocol, never in the URL (URLs end up in access logs)
    const protocols = token ? ["fzascan", "fzascan.bearer." + base64url(token)] : ["fzascan"];
    setConn("connecting", "connecting…");
    const ws = new WebSocket(url, protocols);
    ws.onopen = () => { retry = 500; setConn("open", "live"); };
    ws.onmessage = (ev) => show(JSON.parse(ev.data));
    ws.onclose = (ev) => {
      setConn("closed", "reconnecting" + (ev.code === 1013 ? " (was too slow)" : "") + "…");
      setTimeout(connect, retry);
      retry = Math.min(retry * 2, 5000);
    };
  }
  connect();
})();
