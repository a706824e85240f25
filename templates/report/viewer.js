// prebent-cad report: a small self-contained WebGL viewer for the standard rods' swept solids
// and the aligned member centre lines (rod frame, mm). No libraries, no network.
// Drag rotates, the wheel zooms, double-click or "reset view" restores the first view.
(function () {
  "use strict";

  var BACKGROUND = [0.957, 0.965, 0.973];
  var SOLID = [0.62, 0.67, 0.74];
  var MEMBER = [0.20, 0.42, 0.75];
  var BEYOND = [0.75, 0.16, 0.12];
  var CURVE = [0.07, 0.07, 0.07];

  function decode(b64, Type) {
    var bin = atob(b64);
    var bytes = new Uint8Array(bin.length);
    for (var i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
    return new Type(bytes.buffer);
  }

  // 4x4 matrices, column-major as WebGL expects.
  function multiply(a, b) {
    var out = new Float32Array(16);
    for (var c = 0; c < 4; c++) {
      for (var r = 0; r < 4; r++) {
        var s = 0;
        for (var k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
        out[c * 4 + r] = s;
      }
    }
    return out;
  }
  function identity() { return new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]); }
  function translation(x, y, z) { var m = identity(); m[12] = x; m[13] = y; m[14] = z; return m; }
  function rotationX(a) {
    var c = Math.cos(a), s = Math.sin(a);
    return new Float32Array([1, 0, 0, 0, 0, c, s, 0, 0, -s, c, 0, 0, 0, 0, 1]);
  }
  function rotationY(a) {
    var c = Math.cos(a), s = Math.sin(a);
    return new Float32Array([c, 0, -s, 0, 0, 1, 0, 0, s, 0, c, 0, 0, 0, 0, 1]);
  }
  function perspective(fovy, aspect, near, far) {
    var f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0]);
  }
  // Rod frame to screen: rod x to the right, rod z (the chord, sacral end at the bottom) up,
  // so the first view is the sagittal one.
  var BASE = new Float32Array([1, 0, 0, 0, 0, 0, -1, 0, 0, 1, 0, 0, 0, 0, 0, 1]);

  function normals(pos, idx) {
    var n = new Float32Array(pos.length);
    for (var t = 0; t < idx.length; t += 3) {
      var a = idx[t] * 3, b = idx[t + 1] * 3, c = idx[t + 2] * 3;
      var ux = pos[b] - pos[a], uy = pos[b + 1] - pos[a + 1], uz = pos[b + 2] - pos[a + 2];
      var vx = pos[c] - pos[a], vy = pos[c + 1] - pos[a + 1], vz = pos[c + 2] - pos[a + 2];
      var nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      for (var j = 0; j < 3; j++) {
        var v = idx[t + j] * 3;
        n[v] += nx; n[v + 1] += ny; n[v + 2] += nz;
      }
    }
    for (var i = 0; i < n.length; i += 3) {
      var l = Math.sqrt(n[i] * n[i] + n[i + 1] * n[i + 1] + n[i + 2] * n[i + 2]) || 1;
      n[i] /= l; n[i + 1] /= l; n[i + 2] /= l;
    }
    return n;
  }

  var VERTEX = [
    "attribute vec3 position;",
    "attribute vec3 normal;",
    "uniform mat4 mvp;",
    "uniform mat3 rotation;",
    "varying vec3 vNormal;",
    "void main() { vNormal = rotation * normal; gl_Position = mvp * vec4(position, 1.0); }"
  ].join("\n");
  var FRAGMENT = [
    "precision mediump float;",
    "varying vec3 vNormal;",
    "uniform vec3 colour;",
    "uniform float lit;",
    "uniform float alpha;",
    "void main() {",
    "  vec3 n = normalize(vNormal);",
    "  float d = abs(n.z);",
    "  float spec = pow(d, 24.0) * 0.25;",
    "  vec3 shaded = colour * (0.30 + 0.70 * d) + vec3(spec);",
    "  gl_FragColor = vec4(mix(colour, shaded, lit), alpha);",
    "}"
  ].join("\n");

  function compile(gl, type, source) {
    var s = gl.createShader(type);
    gl.shaderSource(s, source);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  }

  function message(canvas, text) {
    var p = document.createElement("p");
    p.className = "viewer-message";
    p.textContent = text;
    canvas.parentNode.insertBefore(p, canvas.nextSibling);
    canvas.setAttribute("data-drawn", "no");
  }

  function Viewer(canvas) {
    var data = JSON.parse(document.getElementById(canvas.getAttribute("data-mesh")).textContent);
    var options = { antialias: true, preserveDrawingBuffer: true, alpha: false };
    var gl = canvas.getContext("webgl2", options);
    var uint32 = true;
    if (!gl) {
      gl = canvas.getContext("webgl", options) || canvas.getContext("experimental-webgl", options);
      uint32 = !!(gl && gl.getExtension("OES_element_index_uint"));
    }
    if (!gl) { message(canvas, "WebGL is not available in this browser: no 3D view."); return; }
    if (data.index_bytes === 4 && !uint32) { message(canvas, "This browser's WebGL cannot draw meshes this large."); return; }

    var pos = decode(data.positions, Float32Array);
    var idx = decode(data.indices, data.index_bytes === 4 ? Uint32Array : Uint16Array);
    var nrm = normals(pos, idx);

    var program = gl.createProgram();
    gl.attachShader(program, compile(gl, gl.VERTEX_SHADER, VERTEX));
    gl.attachShader(program, compile(gl, gl.FRAGMENT_SHADER, FRAGMENT));
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(program));
    var loc = {
      position: gl.getAttribLocation(program, "position"),
      normal: gl.getAttribLocation(program, "normal"),
      mvp: gl.getUniformLocation(program, "mvp"),
      rotation: gl.getUniformLocation(program, "rotation"),
      colour: gl.getUniformLocation(program, "colour"),
      lit: gl.getUniformLocation(program, "lit"),
      alpha: gl.getUniformLocation(program, "alpha")
    };

    function buffer(target, array) {
      var b = gl.createBuffer();
      gl.bindBuffer(target, b);
      gl.bufferData(target, array, gl.STATIC_DRAW);
      return b;
    }
    var solid = { pos: buffer(gl.ARRAY_BUFFER, pos), nrm: buffer(gl.ARRAY_BUFFER, nrm),
                  idx: buffer(gl.ELEMENT_ARRAY_BUFFER, idx), count: idx.length };
    var lines = [];
    data.lines.forEach(function (line) {
      var p = decode(line.points, Float32Array);
      lines.push({ buf: buffer(gl.ARRAY_BUFFER, p), count: p.length / 3, colour: line.beyond ? BEYOND : MEMBER });
    });
    var cp = decode(data.curve, Float32Array);
    lines.push({ buf: buffer(gl.ARRAY_BUFFER, cp), count: cp.length / 3, colour: CURVE });

    // Bounding sphere of the solid.
    var lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
    for (var i = 0; i < pos.length; i += 3) {
      for (var k = 0; k < 3; k++) { lo[k] = Math.min(lo[k], pos[i + k]); hi[k] = Math.max(hi[k], pos[i + k]); }
    }
    var centre = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, (lo[2] + hi[2]) / 2];
    var radius = 0.5 * Math.sqrt(Math.pow(hi[0] - lo[0], 2) + Math.pow(hi[1] - lo[1], 2) + Math.pow(hi[2] - lo[2], 2)) || 1;
    var FOV = 30 * Math.PI / 180;
    var view = {};
    function reset() { view.yaw = 0; view.pitch = 0; view.distance = radius / Math.sin(FOV / 2) * 1.05; }
    reset();
    var show = { solid: true, members: true };
    var pending = false;

    function draw() {
      pending = false;
      var dpr = window.devicePixelRatio || 1;
      var w = Math.max(1, Math.round(canvas.clientWidth * dpr)), h = Math.max(1, Math.round(canvas.clientHeight * dpr));
      if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
      gl.viewport(0, 0, w, h);
      gl.clearColor(BACKGROUND[0], BACKGROUND[1], BACKGROUND[2], 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.enable(gl.DEPTH_TEST);
      gl.useProgram(program);

      var model = multiply(rotationX(view.pitch), multiply(rotationY(view.yaw), multiply(BASE, translation(-centre[0], -centre[1], -centre[2]))));
      var near = Math.max(view.distance - 2 * radius, view.distance * 0.01), far = view.distance + 2 * radius;
      var mvp = multiply(perspective(FOV, w / h, near, far), multiply(translation(0, 0, -view.distance), model));
      var rot = new Float32Array([model[0], model[1], model[2], model[4], model[5], model[6], model[8], model[9], model[10]]);
      gl.uniformMatrix4fv(loc.mvp, false, mvp);
      gl.uniformMatrix3fv(loc.rotation, false, rot);

      // Centre lines first (opaque), then the solid see-through when lines are shown.
      gl.disableVertexAttribArray(loc.normal);
      gl.vertexAttrib3f(loc.normal, 0, 0, 1);
      gl.uniform1f(loc.lit, 0);
      gl.uniform1f(loc.alpha, 1);
      if (show.members) {
        lines.forEach(function (line) {
          gl.bindBuffer(gl.ARRAY_BUFFER, line.buf);
          gl.enableVertexAttribArray(loc.position);
          gl.vertexAttribPointer(loc.position, 3, gl.FLOAT, false, 0, 0);
          gl.uniform3fv(loc.colour, line.colour);
          gl.drawArrays(gl.LINE_STRIP, 0, line.count);
        });
      }
      if (show.solid) {
        gl.bindBuffer(gl.ARRAY_BUFFER, solid.pos);
        gl.enableVertexAttribArray(loc.position);
        gl.vertexAttribPointer(loc.position, 3, gl.FLOAT, false, 0, 0);
        gl.bindBuffer(gl.ARRAY_BUFFER, solid.nrm);
        gl.enableVertexAttribArray(loc.normal);
        gl.vertexAttribPointer(loc.normal, 3, gl.FLOAT, false, 0, 0);
        gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, solid.idx);
        gl.uniform3fv(loc.colour, SOLID);
        gl.uniform1f(loc.lit, 1);
        var seeThrough = show.members;
        gl.uniform1f(loc.alpha, seeThrough ? 0.45 : 1);
        if (seeThrough) { gl.enable(gl.BLEND); gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA); gl.depthMask(false); }
        gl.drawElements(gl.TRIANGLES, solid.count, data.index_bytes === 4 ? gl.UNSIGNED_INT : gl.UNSIGNED_SHORT, 0);
        gl.disable(gl.BLEND);
        gl.depthMask(true);
      }
      canvas.setAttribute("data-drawn", "yes");
      canvas.setAttribute("data-triangles", String(solid.count / 3));
    }
    function redraw() { if (!pending) { pending = true; window.requestAnimationFrame(draw); } }

    var drag = null;
    canvas.addEventListener("pointerdown", function (e) {
      drag = { x: e.clientX, y: e.clientY };
      canvas.setPointerCapture(e.pointerId);
    });
    canvas.addEventListener("pointermove", function (e) {
      if (!drag) return;
      view.yaw += (e.clientX - drag.x) * 0.01;
      view.pitch = Math.max(-Math.PI / 2, Math.min(Math.PI / 2, view.pitch + (e.clientY - drag.y) * 0.01));
      drag = { x: e.clientX, y: e.clientY };
      redraw();
    });
    function release() { drag = null; }
    canvas.addEventListener("pointerup", release);
    canvas.addEventListener("pointercancel", release);
    canvas.addEventListener("wheel", function (e) {
      e.preventDefault();
      view.distance = Math.max(radius * 0.2, Math.min(radius * 20, view.distance * Math.exp(e.deltaY * 0.0015)));
      redraw();
    }, { passive: false });
    canvas.addEventListener("dblclick", function () { reset(); redraw(); });
    window.addEventListener("resize", redraw);

    this.reset = function () { reset(); redraw(); };
    this.set = function (what, on) { show[what] = on; redraw(); };
    this.draw = draw;
    draw();
  }

  function start() {
    var viewers = {};
    Array.prototype.forEach.call(document.querySelectorAll("canvas.viewer"), function (canvas) {
      try {
        viewers[canvas.id] = new Viewer(canvas);
      } catch (err) {
        message(canvas, "3D view failed: " + err.message);
        throw err;
      }
    });
    function wire(selector, action) {
      Array.prototype.forEach.call(document.querySelectorAll(selector), function (el) {
        var v = viewers[el.getAttribute("data-viewer")];
        if (v && v.reset) el.addEventListener(el.tagName === "BUTTON" ? "click" : "change", function () { action(v, el); });
      });
    }
    wire(".viewer-reset", function (v) { v.reset(); });
    wire(".viewer-solid", function (v, el) { v.set("solid", el.checked); });
    wire(".viewer-members", function (v, el) { v.set("members", el.checked); });
  }

  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start);
  else start();
})();
