// dwg web player's worker: owns an Engine (skin.js) and answers one frame request at a time, so
// skinning, SH colour, NRDeform and the depth sort run off the page's thread.
"use strict";
importScripts("skin.js");
let engine = null;
self.onmessage = async (e) => {
  const msg = e.data;
  try {
    if (msg.type === "init") {
      engine = new Engine(msg.meta, msg.buf, msg.motions, null);
      postMessage({ type: "ready", id: msg.id, shape: engine.shape, color: engine.color });
    } else if (msg.type === "deform") {
      if (msg.on && !engine.deform) engine.deform = await makeDeform(engine.meta);
      engine.useDeform = msg.on;
      postMessage({ type: "deform", id: msg.id, on: msg.on });
    } else if (msg.type === "frame") {
      const r = await engine.frame(msg.motion, msg.frame, msg.view, msg.fresh);
      r.type = "frame"; r.id = msg.id;
      r.order = r.order.slice(0, r.count);  // copies: the engine keeps its buffers for the next frame
      postMessage(r);
    }
  } catch (err) {
    postMessage({ type: "error", id: msg.id, message: String(err && err.message || err) });
  }
};
