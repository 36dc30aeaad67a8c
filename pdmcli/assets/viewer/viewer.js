/* pdm's interactive point-cloud / mesh viewer: the WebGL view of the run report (RUN/viz/index.html) and of
 * `pdm view FILE`. Written for pdm (MIT, like the package); it needs three.js loaded before it as a classic
 * script (window.THREE: three@0.149.0 build/three.min.js, shipped next to this file), because Chrome refuses
 * ES-module imports from file:// pages.
 *
 * Every div of class pdm-viewer holds one JSON script element (type application/json) of class
 * pdm-viewer-data, written by pdmcli/viz/viewer.py:
 *   {"view": {"azimuth": deg, "elevation": deg},
 *    "items": [{"label": str, "panels": [panel, ...]}, ...]}
 *   panel: {"title": str, "color": [r, g, b] (0-255),
 *           "points": base64 float32 little-endian xyz (3 n values), "n": n}
 *        | {"title", "color", "mesh": {"positions": base64 float32 xyz, "faces": base64 uint32 (3 per face),
 *                                      "n_vertices": int, "n_faces": int}}
 *        | {"title", "color", "missing": "why there is nothing to draw"}
 * One item is shown at a time (a <select> picks it); its panels sit side by side and share one camera, so the
 * reconstruction and its ground truth turn together. Object frame: y up (ShapeNet v1); the camera sits at
 * (cos el cos az, sin el, cos el sin az) around the item's bounding-box centre, the R2N2 / grid convention,
 * so the first view equals the grid's first column.
 * Drag: rotate; wheel: zoom; double-click: reset; with the canvas focused (click it), arrow keys rotate by 10
 * degrees and + / - resize the points.
 * window.pdmViewers lists the viewers' states (tests read it); rendering happens only when something changes.
 */
(function () {
  "use strict";

  var FOV = 30; // degrees, vertical
  var BACKGROUND = 0xf6f6f6;
  var GAP = 0xdddddd;

  function decode(b64, Type) {
    var s = atob(b64), bytes = new Uint8Array(s.length);
    for (var i = 0; i < s.length; i++) bytes[i] = s.charCodeAt(i);
    return new Type(bytes.buffer);
  }

  function fallback(root, why) {
    var p = document.createElement("p");
    p.className = "pdm-viewer-fallback";
    p.textContent = "Interactive view unavailable (" + why + "); the static pictures show the same objects.";
    root.innerHTML = "";
    root.appendChild(p);
    return {error: why};
  }

  var POINT_VERTEX = [
    "uniform float uSize;", "uniform float uScale;", "varying float vDepth;",
    "void main() {",
    "  vec4 mv = modelViewMatrix * vec4(position, 1.0);",
    "  gl_Position = projectionMatrix * mv;",
    "  gl_PointSize = max(1.5, uSize * uScale / -mv.z);",  // a world-size disk, in framebuffer pixels
    "  vDepth = -mv.z;",
    "}"].join("\n");
  var POINT_FRAGMENT = [
    "uniform vec3 uColor;", "uniform float uNear;", "uniform float uFar;", "varying float vDepth;",
    "void main() {",
    "  vec2 c = gl_PointCoord * 2.0 - 1.0;",
    "  float r2 = dot(c, c);",
    "  if (r2 > 1.0) discard;",                             // round points
    "  float light = 0.6 + 0.4 * sqrt(1.0 - r2);",          // a sphere-like highlight
    "  float t = clamp((vDepth - uNear) / max(uFar - uNear, 1e-6), 0.0, 1.0);",
    "  vec3 far = mix(uColor, vec3(1.0), 0.6);",            // depth cue: far points paler, as the PNGs
    "  gl_FragColor = vec4(mix(uColor * light, far, 0.75 * t), 1.0);",
    "}"].join("\n");

  function buildPanel(THREE, panel) {
    var color = new THREE.Color(panel.color[0] / 255, panel.color[1] / 255, panel.color[2] / 255);
    var scene = new THREE.Scene(), geometry, object, material, positions;
    if (panel.points) {
      positions = decode(panel.points, Float32Array);
      geometry = new THREE.BufferGeometry();
      geometry.setAttribute("position", new THREE.BufferAttribute(positions, 3));
      material = new THREE.ShaderMaterial({
        uniforms: {uSize: {value: 0.01}, uScale: {value: 1}, uColor: {value: color},
                   uNear: {value: 0}, uFar: {value: 1}},
        vertexShader: POINT_VERTEX, fragmentShader: POINT_FRAGMENT});
      object = new THREE.Points(geometry, material);
    } else if (panel.mesh) {
      positions = decode(panel.mesh.positions, Float32Array);
      geometry = new THREE.BufferGeometry();
      geometry.setAttribute("position", new THREE.BufferAttribute(positions, 3));
      geometry.setIndex(new THREE.BufferAttribute(decode(panel.mesh.faces, Uint32Array), 1));
      // Flat shading needs no normals (the shader takes them from screen-space derivatives); double-sided
      // because dataset meshes rarely have consistent winding.
      material = new THREE.MeshPhongMaterial({color: color, flatShading: true, side: THREE.DoubleSide,
                                              shininess: 10});
      object = new THREE.Mesh(geometry, material);
      scene.add(new THREE.HemisphereLight(0xffffff, 0x555555, 0.75));
    } else {
      return {scene: scene, positions: null, material: null, n: 0, missing: panel.missing || "nothing to draw"};
    }
    scene.add(object);
    var light = null;
    if (panel.mesh) { light = new THREE.DirectionalLight(0xffffff, 0.6); scene.add(light); }
    return {scene: scene, positions: positions, material: material, geometry: geometry, light: light,
            n: positions.length / 3, points: !!panel.points, missing: null};
  }

  function bounds(panels) {
    var lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    panels.forEach(function (p) {
      if (!p.positions) return;
      for (var i = 0; i < p.positions.length; i += 3)
        for (var k = 0; k < 3; k++) {
          var v = p.positions[i + k];
          if (v < lo[k]) lo[k] = v;
          if (v > hi[k]) hi[k] = v;
        }
    });
    if (!(lo[0] <= hi[0])) return {center: [0, 0, 0], radius: 1};
    var c = [0, 1, 2].map(function (k) { return (lo[k] + hi[k]) / 2; });
    var r = 0.5 * Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]);
    return {center: c, radius: r > 0 ? r : 1};
  }

  function Viewer(root, data) {
    var THREE = window.THREE;
    var self = this;
    this.root = root;
    this.data = data;
    this.view = data.view || {azimuth: 30, elevation: 20};
    this.renders = 0;
    this.error = null;

    var bar = document.createElement("div");
    bar.className = "pdm-viewer-bar";
    var select = document.createElement("select");
    data.items.forEach(function (item, i) {
      var o = document.createElement("option");
      o.value = String(i);
      o.textContent = item.label;
      select.appendChild(o);
    });
    if (data.items.length < 2) select.style.display = "none";
    var hint = document.createElement("span");
    hint.className = "pdm-viewer-hint";
    hint.textContent = "drag: rotate · wheel: zoom · +/-: point size · double-click: reset";
    bar.appendChild(select);
    bar.appendChild(hint);
    var stage = document.createElement("div");
    stage.className = "pdm-viewer-stage";
    var canvas = document.createElement("canvas");
    canvas.tabIndex = 0;
    stage.appendChild(canvas);
    root.appendChild(bar);
    root.appendChild(stage);
    this.canvas = canvas;
    this.stage = stage;
    // preserveDrawingBuffer: the picture stays in the buffer between on-demand renders (screenshots, copies).
    this.renderer = new THREE.WebGLRenderer({canvas: canvas, antialias: true, preserveDrawingBuffer: true});
    this.renderer.setPixelRatio(window.devicePixelRatio || 1);
    this.camera = new THREE.PerspectiveCamera(FOV, 1, 0.01, 100);
    select.addEventListener("change", function () { self.show(Number(select.value)); });

    var drag = null;
    canvas.addEventListener("pointerdown", function (e) {
      drag = {x: e.clientX, y: e.clientY};
      if (canvas.setPointerCapture) canvas.setPointerCapture(e.pointerId);
    });
    canvas.addEventListener("pointermove", function (e) {
      if (!drag) return;
      // The object follows the pointer: dragging right moves the camera to its left (azimuth up), dragging
      // down moves it up.
      self.rotate((e.clientX - drag.x) * 0.5, (e.clientY - drag.y) * 0.5);
      drag = {x: e.clientX, y: e.clientY};
    });
    ["pointerup", "pointercancel"].forEach(function (t) { canvas.addEventListener(t, function () { drag = null; }); });
    canvas.addEventListener("wheel", function (e) {
      e.preventDefault();
      self.zoom = Math.min(8, Math.max(0.2, self.zoom * Math.exp(e.deltaY * 0.001)));
      self.request();
    }, {passive: false});
    canvas.addEventListener("dblclick", function () { self.reset(); });
    canvas.addEventListener("keydown", function (e) {
      var d = {ArrowLeft: [-10, 0], ArrowRight: [10, 0], ArrowUp: [0, -10], ArrowDown: [0, 10]}[e.key];
      if (d) { e.preventDefault(); self.rotate(d[0], d[1]); }
      var k = {"+": 1.25, "=": 1.25, "-": 0.8}[e.key];
      if (k) { e.preventDefault(); self.pointScale = Math.min(6, Math.max(0.2, self.pointScale * k)); self.request(); }
    });
    window.addEventListener("resize", function () { self.request(); });
    this.show(0);
  }

  Viewer.prototype.reset = function () {
    this.azimuth = this.view.azimuth;
    this.elevation = this.view.elevation;
    this.zoom = 1;
    this.pointScale = 1;
    this.request();
  };

  Viewer.prototype.rotate = function (dAzimuth, dElevation) {
    this.azimuth = (this.azimuth + dAzimuth) % 360;
    this.elevation = Math.max(-89, Math.min(89, this.elevation + dElevation));
    this.request();
  };

  Viewer.prototype.show = function (index) {
    var THREE = window.THREE, self = this;
    (this.panels || []).forEach(function (p) {
      if (p.geometry) p.geometry.dispose();
      if (p.material) p.material.dispose();
    });
    Array.prototype.slice.call(this.stage.querySelectorAll(".pdm-viewer-title"))
      .forEach(function (el) { el.remove(); });
    var item = this.data.items[index];
    this.index = index;
    this.panels = item.panels.map(function (panel) { return buildPanel(THREE, panel); });
    this.frame = bounds(this.panels);
    var n = this.panels.length;
    item.panels.forEach(function (panel, i) {
      var t = document.createElement("div");
      t.className = "pdm-viewer-title";
      t.style.left = (100 * i / n) + "%";
      t.style.width = (100 / n) + "%";
      var p = self.panels[i];
      t.textContent = panel.title + (p.missing ? " (" + p.missing + ")" : p.points ? " · " + p.n + " points" : "");
      self.stage.appendChild(t);
    });
    // Disk size: about the spacing of n points spread over the object's surface (~ radius^2), n of the densest
    // panel: one size for all panels, as the static pictures, so a sparse cloud looks sparse.
    var dense = Math.max.apply(null, this.panels.map(function (p) { return p.points ? p.n : 1; }));
    this.pointSize = 1.7 * this.frame.radius / Math.sqrt(dense);
    this.reset();
  };

  Viewer.prototype.request = function () {
    var self = this;
    if (this.pending) return;
    this.pending = true;
    window.requestAnimationFrame(function () { self.pending = false; self.render(); });
  };

  Viewer.prototype.render = function () {
    var n = this.panels.length;
    var w = this.stage.clientWidth || 600;
    var h = Math.round(Math.min(w / n, 520));
    this.canvas.style.width = w + "px";
    this.canvas.style.height = h + "px";
    this.renderer.setSize(w, h, false);
    var r = this.renderer, cam = this.camera, f = this.frame;
    var az = this.azimuth * Math.PI / 180, el = this.elevation * Math.PI / 180;
    var dist = this.zoom * f.radius / Math.sin(FOV * Math.PI / 360);
    cam.position.set(f.center[0] + dist * Math.cos(el) * Math.cos(az), f.center[1] + dist * Math.sin(el),
                     f.center[2] + dist * Math.cos(el) * Math.sin(az));
    cam.up.set(0, 1, 0);
    cam.lookAt(f.center[0], f.center[1], f.center[2]);
    cam.near = Math.max(dist - 2 * f.radius, dist * 0.01);
    cam.far = dist + 2 * f.radius;
    var pw = w / n;
    cam.aspect = pw / h;
    cam.updateProjectionMatrix();
    // Framebuffer pixels per world unit at view depth 1 (gl_PointSize is in framebuffer pixels).
    var scale = h * r.getPixelRatio() / (2 * Math.tan(FOV * Math.PI / 360));
    r.setScissorTest(true);
    r.setViewport(0, 0, w, h);
    r.setScissor(0, 0, w, h);
    r.setClearColor(GAP, 1);
    r.clear();
    for (var i = 0; i < n; i++) {
      // A 1-pixel gap between panels (the GAP colour shows through).
      var p = this.panels[i];
      var x0 = Math.round(i * pw) + (i > 0 ? 1 : 0), x1 = Math.round((i + 1) * pw) - (i < n - 1 ? 1 : 0);
      r.setViewport(x0, 0, x1 - x0, h);
      r.setScissor(x0, 0, x1 - x0, h);
      r.setClearColor(BACKGROUND, 1);
      r.clear();
      if (p.points) {
        var u = p.material.uniforms;
        u.uScale.value = scale;
        u.uSize.value = this.pointSize * this.pointScale;
        u.uNear.value = dist - f.radius;
        u.uFar.value = dist + f.radius;
      }
      if (p.light) p.light.position.copy(cam.position);
      r.render(p.scene, cam);
    }
    r.setScissorTest(false);
    this.renders += 1;
  };

  function start() {
    window.pdmViewers = [];
    var roots = document.querySelectorAll(".pdm-viewer");
    Array.prototype.forEach.call(roots, function (root) {
      var state;
      try {
        var tag = root.querySelector("script.pdm-viewer-data");
        var data = JSON.parse(tag.textContent);
        root.removeChild(tag);
        if (!window.THREE) state = fallback(root, "three.js did not load");
        else if (!data.items || !data.items.length) state = fallback(root, "no objects");
        else state = new Viewer(root, data);
      } catch (err) {
        state = fallback(root, "WebGL or the viewer failed: " + (err && err.message ? err.message : err));
      }
      window.pdmViewers.push(state);
    });
  }

  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start);
  else start();
})();
