/* instrack browse: the index and sample pages. Plain JavaScript, no library; the data come as
   scripts (window.INSTRACK_INDEX, window.INSTRACK_SAMPLE) so that the site opens from disk. */
"use strict";

var InsTrackBrowse = (function () {
  var PAGE = 50;
  var TYPES = ["point", "box", "mask", "text"];
  var MODEL_COLOURS = [[255, 80, 200], [40, 200, 255]];

  function el(tag, attrs, kids) {
    var e = document.createElement(tag);
    Object.keys(attrs || {}).forEach(function (k) {
      if (k === "text") e.textContent = attrs[k];
      else if (k === "cls") e.className = attrs[k];
      else e.setAttribute(k, attrs[k]);
    });
    (kids || []).forEach(function (c) { e.appendChild(typeof c === "string" ? document.createTextNode(c) : c); });
    return e;
  }
  function $(id) { return document.getElementById(id); }
  function pct(x) { return x === null || x === undefined ? "-" : (100 * x).toFixed(1); }
  function fixed(x, n) { return x === null || x === undefined ? "-" : Number(x).toFixed(n); }

  /* ----------------------------------------------------------------------------- index */
  function columns(models) {
    var cols = [["key", "sample"], ["scene", "scene"], ["clip", "clip"], ["frames", "frames"],
                ["objects", "objects"]];
    TYPES.forEach(function (t) { cols.push(["type:" + t, t]); });
    cols.push(["sources", "text sources"], ["worst_fit", "worst pose fit"]);
    models.forEach(function (m) { cols.push(["miou:" + m, m + " S-mIoU"]); });
    return cols;
  }
  function value(row, col) {
    if (col.indexOf("type:") === 0) return row.types[col.slice(5)] || 0;
    if (col.indexOf("miou:") === 0) { var v = row.miou[col.slice(5)]; return v === undefined ? null : v; }
    if (col === "sources") return row.sources.join(", ");
    return row[col];
  }
  function compare(a, b) {
    if (a === b) return 0;
    if (a === null || a === undefined) return 1;
    if (b === null || b === undefined) return -1;
    return a < b ? -1 : 1;
  }

  function index() {
    var D = window.INSTRACK_INDEX;
    var st = {sort: "key", dir: 1, page: 0};
    var per = Number(new URLSearchParams(window.location.search).get("per_page")) || PAGE;
    var cols = columns(D.models);
    $("title").textContent = "InsTrack samples: " + D.split + " (" + D.samples.length + ")";
    var sources = {};
    D.samples.forEach(function (r) { r.sources.forEach(function (s) { sources[s] = 1; }); });
    Object.keys(sources).sort().forEach(function (s) { $("f-source").appendChild(el("option", {text: s})); });
    D.models.forEach(function (m, i) {
      $("f-models").appendChild(el("label", {}, [m + " S-mIoU at most ",
        el("input", {id: "f-miou-" + i, "data-model": m, type: "number", step: "1", min: "0", max: "100", size: "4"})]));
    });
    cols.forEach(function (c) {
      var th = el("th", {"data-col": c[0], text: c[1]});
      th.addEventListener("click", function () {
        st.dir = st.sort === c[0] ? -st.dir : 1; st.sort = c[0]; st.page = 0; render();
      });
      $("head").appendChild(th);
    });
    function keep(r) {
      var t = $("f-type").value, lab = $("f-label").value.trim().toLowerCase();
      var src = $("f-source").value, fit = $("f-fit").value;
      if (t && !(r.types[t] > 0)) return false;
      if (lab && !r.labels.some(function (l) { return l.toLowerCase().indexOf(lab) >= 0; })) return false;
      if (src && r.sources.indexOf(src) < 0) return false;
      if (fit !== "" && !(r.worst_fit !== null && r.worst_fit < Number(fit))) return false;
      for (var i = 0; i < D.models.length; i++) {
        var v = $("f-miou-" + i).value, m = D.models[i];
        if (v !== "" && !(r.miou[m] !== null && r.miou[m] !== undefined && r.miou[m] <= Number(v))) return false;
      }
      return true;
    }
    function render() {
      var rows = D.samples.filter(keep);
      rows.sort(function (a, b) {  /* a sample without the value ("-") last either way */
        var va = value(a, st.sort), vb = value(b, st.sort), na = va === null || va === undefined, nb = vb === null || vb === undefined;
        if (na !== nb) return na ? 1 : -1;
        return st.dir * compare(va, vb) || compare(a.key, b.key);
      });
      var pages = Math.max(1, Math.ceil(rows.length / per));
      st.page = Math.min(st.page, pages - 1);
      var body = $("rows");
      body.textContent = "";
      rows.slice(st.page * per, (st.page + 1) * per).forEach(function (r) {
        var tr = el("tr", {"data-key": r.key});
        cols.forEach(function (c) {
          var v = value(r, c[0]);
          if (c[0] === "key") tr.appendChild(el("td", {}, [el("a", {href: "sample.html?key=" + encodeURIComponent(r.key), text: r.key})]));
          else tr.appendChild(el("td", {text: v === null || v === undefined ? "-" : String(v)}));
        });
        body.appendChild(tr);
      });
      $("count").textContent = rows.length + " of " + D.samples.length + " samples";
      $("page").textContent = "page " + (st.page + 1) + " of " + pages;
      $("prev").disabled = st.page === 0;
      $("next").disabled = st.page >= pages - 1;
      Array.prototype.forEach.call(document.querySelectorAll("#head th"), function (th) {
        th.className = th.getAttribute("data-col") === st.sort ? (st.dir > 0 ? "asc" : "desc") : "";
      });
    }
    ["f-type", "f-label", "f-source", "f-fit"].concat(D.models.map(function (m, i) { return "f-miou-" + i; }))
      .forEach(function (id) {
        ["input", "change"].forEach(function (ev) { $(id).addEventListener(ev, function () { st.page = 0; render(); }); });
      });
    $("prev").addEventListener("click", function () { st.page -= 1; render(); });
    $("next").addEventListener("click", function () { st.page += 1; render(); });
    render();
  }

  /* ----------------------------------------------------------------------------- drawing */
  function paintRuns(canvas, w, h, runs, colourOf) {
    /* runs: flat [value, length, ...] row-major; colourOf(value) -> [r, g, b, a] or null */
    canvas.width = w; canvas.height = h;
    var ctx = canvas.getContext("2d");
    var img = ctx.createImageData(w, h), px = img.data, pos = 0;
    for (var i = 0; i < runs.length; i += 2) {
      var c = colourOf(runs[i]), n = runs[i + 1];
      if (c) for (var k = pos; k < pos + n; k++) { var o = 4 * k; px[o] = c[0]; px[o + 1] = c[1]; px[o + 2] = c[2]; px[o + 3] = c[3]; }
      pos += n;
    }
    ctx.putImageData(img, 0, 0);
  }
  function svg(tag, attrs) {
    var e = document.createElementNS("http://www.w3.org/2000/svg", tag);
    Object.keys(attrs).forEach(function (k) { e.setAttribute(k, attrs[k]); });
    return e;
  }
  function promptLayer(p, w, h) {
    var s = svg("svg", {viewBox: "0 0 " + w + " " + h, "class": "prompt-layer"});
    (p.mask_outline || []).forEach(function (poly) {
      var pts = [];
      for (var i = 0; i < poly.length; i += 2) pts.push(poly[i] + "," + poly[i + 1]);
      s.appendChild(svg("polygon", {points: pts.join(" "), "class": "mask-outline"}));
    });
    if (p.box) s.appendChild(svg("rect", {x: p.box[0], y: p.box[1], width: p.box[2] - p.box[0], height: p.box[3] - p.box[1], "class": "box"}));
    (p.points || []).forEach(function (q) { s.appendChild(svg("circle", {cx: q[0], cy: q[1], r: 4, "class": "click"})); });
    if (p.centre_point) {
      var c = p.centre_point;
      s.appendChild(svg("path", {d: "M" + (c[0] - 6) + "," + c[1] + "h12M" + c[0] + "," + (c[1] - 6) + "v12", "class": "centre"}));
    }
    return s;
  }

  /* ----------------------------------------------------------------------------- sample */
  function sample() {
    var key = new URLSearchParams(window.location.search).get("key");
    if (!key) { $("title").textContent = "no sample given (sample.html?key=...)"; return; }
    var tag = document.createElement("script");
    tag.src = "data/s/" + encodeURIComponent(key) + ".js";
    tag.onload = function () { renderSample(window.INSTRACK_SAMPLE); };
    tag.onerror = function () { $("title").textContent = "no sample " + key + " in this site"; };
    document.head.appendChild(tag);
  }

  function renderSample(S) {
    var models = Object.keys(S.predictions || {}).sort();
    var on = {}, colour = {}, label = {};
    S.objects.forEach(function (o) { on[o.object_id] = true; colour[o.object_id] = o.colour; label[o.object_id] = o.label; });
    var st = {prompt: 0, picked: models.slice(0, 2), frame: null};
    document.title = "InsTrack " + S.key;
    $("title").textContent = S.key;
    var sp = S.spread || {};
    $("summary").textContent = "scene " + S.scene_id + ", clip " + S.clip + ", " + S.split + ", " +
      S.frames.length + " frames, " + S.objects.length + " objects; views up to " +
      fixed(sp.view_angle_deg, 0) + " deg apart, cameras " + fixed(sp.baseline_m, 2) + " m";

    S.objects.forEach(function (o) {
      var box = el("input", {type: "checkbox", "class": "obj-toggle", "data-id": o.object_id});
      box.checked = true;
      box.addEventListener("change", function () { on[o.object_id] = box.checked; drawAll(); });
      var seen = o.visible_px.filter(function (v) { return v > 0; }).length;
      var sw = el("span", {"class": "swatch", style: "background: rgb(" + o.colour.join(",") + ")"});
      $("legend").appendChild(el("label", {"class": "obj"}, [box, sw, o.object_id + " " + o.label + " (" + seen + " frames)"]));
    });
    function setAll(v) {
      Array.prototype.forEach.call(document.querySelectorAll(".obj-toggle"), function (b) { b.checked = v; on[b.getAttribute("data-id")] = v; });
      drawAll();
    }
    $("all-on").addEventListener("click", function () { setAll(true); });
    $("all-off").addEventListener("click", function () { setAll(false); });
    $("overlay").addEventListener("change", drawAll);
    $("target-only").addEventListener("change", drawAll);
    models.forEach(function (m, i) {
      if (i > 1) return;
      var sel = el("select", {id: "model-" + "ab"[i]});
      models.forEach(function (n) { var o = el("option", {text: n}); o.selected = n === st.picked[i]; sel.appendChild(o); });
      sel.addEventListener("change", function () { st.picked[i] = sel.value; drawAll(); });
      $("model-pick").appendChild(el("label", {}, ["model " + "AB"[i] + " ", sel]));
    });

    var head = el("tr", {}, ["", "prompt", "type", "objects", "reference", "text / label", "source"].map(function (h) { return el("th", {text: h}); }));
    models.forEach(function (m) { head.appendChild(el("th", {text: m + " S-mIoU / S-SR"})); });
    $("prompts-head").appendChild(head);
    S.prompts.forEach(function (p, i) {
      var radio = el("input", {type: "radio", name: "prompt", value: String(i)});
      radio.checked = i === 0;
      radio.addEventListener("change", function () { st.prompt = i; drawAll(); });
      var names = p.object_ids.map(function (t) { return t + " " + (label[t] || "?"); }).join(", ");
      var tr = el("tr", {"class": "prompt-row", "data-pid": p.prompt_id}, [el("td", {}, [radio]),
        el("td", {text: p.prompt_id}), el("td", {text: p.type}), el("td", {text: names}),
        el("td", {text: S.frames[p.ref_frame].frame_id}),
        el("td", {text: p.text ? "\u201c" + p.text + "\u201d" : (p.label || "")}),
        el("td", {text: p.type === "text" ? p.source + (p.category ? " (" + p.category + ")" : "") : p.source})]);
      models.forEach(function (m) {
        var r = S.predictions[m][p.prompt_id];
        tr.appendChild(el("td", {"class": "score", "data-model": m, text: r ? pct(r.s_miou) + " / " + pct(r.s_sr) : "-"}));
      });
      tr.addEventListener("click", function (ev) { if (ev.target !== radio) { radio.checked = true; st.prompt = i; drawAll(); } });
      $("prompt-rows").appendChild(tr);
    });

    S.frames.forEach(function (f, i) {
      var tile = el("div", {"class": "tile", "data-frame": i}, [
        el("div", {"class": "stack"}, [el("img", {src: "img/" + S.key + "/f" + pad(i) + ".t.jpg", alt: f.frame_id, "class": "thumb"}),
                                        el("canvas", {"class": "ov"})]),
        el("div", {"class": "cap"})]);
      tile.addEventListener("click", function () { st.frame = i; drawViewer(); });
      $("frames").appendChild(tile);
    });
    $("close").addEventListener("click", function () { st.frame = null; $("viewer").hidden = true; });

    function instColour(v) {
      if (!$("overlay").checked || v === 0 || !on[v] || !colour[v]) return null;
      if ($("target-only").checked && !(S.prompts.length && S.prompts[st.prompt].object_ids.indexOf(v) >= 0)) return null;
      var c = colour[v]; return [c[0], c[1], c[2], 150];
    }
    function caption(i) {
      var f = S.frames[i], p = S.prompts[st.prompt], fit = f.pose_fit || {};
      var cap = [el("div", {text: f.frame_id + (p && i === p.ref_frame ? " (reference)" : "")}),
                 el("div", {text: "pose fit " + fixed(fit.agree, 3) + ", " + fixed(fit.median_abs_m, 3) + " m"})];
      if (!p) return cap;
      var vis = 0;
      S.objects.forEach(function (o) { if (p.object_ids.indexOf(o.object_id) >= 0) vis += o.visible_px[i]; });
      var kind = p.scored ? p.scored[i] : "present";
      cap.push(el("div", {text: "target " + vis + " px, " + p.angles[i] + " deg from the reference; " +
        (kind === "present" ? "scored" : "not scored: " + kind)}));
      st.picked.forEach(function (m) {
        var r = (S.predictions[m] || {})[p.prompt_id];
        var v = r && r.frame_iou ? r.frame_iou[String(i)] : undefined;
        cap.push(el("div", {}, [m + " IoU ", el("span", {"class": "iou", "data-model": m, "data-frame": i, text: fixed(v, 3)})]));
      });
      return cap;
    }
    function drawAll() {
      Array.prototype.forEach.call(document.querySelectorAll(".prompt-row"), function (tr, i) { tr.className = "prompt-row" + (i === st.prompt ? " on" : ""); });
      Array.prototype.forEach.call(document.querySelectorAll(".tile"), function (tile) {
        var i = Number(tile.getAttribute("data-frame")), f = S.frames[i];
        paintRuns(tile.querySelector("canvas"), f.width, f.height, f.runs, instColour);
        var cap = tile.querySelector(".cap"); cap.textContent = "";
        caption(i).forEach(function (c) { cap.appendChild(c); });
        tile.className = "tile" + (S.prompts.length && i === S.prompts[st.prompt].ref_frame ? " ref" : "");
      });
      if (st.frame !== null) drawViewer();
    }
    function panel(title, i, paint, extra) {
      var f = S.frames[i];
      var cv = el("canvas", {"class": "ov"});
      paint(cv);
      var stack = el("div", {"class": "stack big"}, [el("img", {src: "img/" + S.key + "/f" + pad(i) + ".jpg", alt: f.frame_id}), cv]);
      if (extra) stack.appendChild(extra);
      return el("figure", {"class": "panel"}, [stack, el("figcaption", {text: title})]);
    }
    function drawViewer() {
      var i = st.frame, f = S.frames[i], p = S.prompts[st.prompt];
      $("viewer").hidden = false;
      $("viewer-title").textContent = f.frame_id + " (" + f.full_width + "x" + f.full_height + " in the shard, shown at " + f.width + "x" + f.height + ")";
      var box = $("panels"); box.textContent = "";
      if (!p) {
        box.appendChild(panel("ground truth", i, function (cv) { paintRuns(cv, f.width, f.height, f.runs, instColour); }, null));
        return;
      }
      var layer = i === p.ref_frame ? promptLayer(p, f.width, f.height) : null;
      box.appendChild(panel("ground truth" + (layer ? ", the prompt on its reference frame" : ""), i,
        function (cv) { paintRuns(cv, f.width, f.height, f.runs, instColour); }, layer));
      st.picked.forEach(function (m, j) {
        var r = (S.predictions[m] || {})[p.prompt_id];
        if (!r) return;
        var v = r.frame_iou ? r.frame_iou[String(i)] : undefined;
        var c = MODEL_COLOURS[j];
        var fig = panel(m + ": IoU " + fixed(v, 3) + "; prompt S-mIoU " + pct(r.s_miou) + ", S-SR " + pct(r.s_sr), i, function (cv) {
          paintRuns(cv, f.width, f.height, r.masks[i], function (b) {
            return b ? [c[0], c[1], c[2], 150] : null;
          });
        }, null);
        fig.setAttribute("data-model", m);
        box.appendChild(fig);
      });
      var truth = el("div", {"class": "cap"}, ["target: " + p.object_ids.map(function (t) { return t + " " + (label[t] || "?"); }).join(", ")]);
      box.appendChild(truth);
    }
    drawAll();
  }
  function pad(i) { return ("00" + i).slice(-3); }

  return {index: index, sample: sample, paintRuns: paintRuns};
})();
