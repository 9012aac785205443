// bptdata review: a small WebGL 2 mesh viewer (orbit, zoom, wireframe), written for this page.
// MeshViewer(canvas).show(buffer) takes the server's mesh format (see bptdata/review/meshes.py:
// uint32 V, uint32 F, V*3 int16 coordinates padded to 4 bytes, F*3 uint32 indices).
"use strict";
(function () {
  const VS = `#version 300 es
in vec3 pos;
uniform mat4 mv, proj;
out vec3 vpos;
void main() { vec4 p = mv * vec4(pos, 1.0); vpos = p.xyz; gl_Position = proj * p; }`;
  // flat shading from the screen-space derivatives of the position: no normals to upload
  const FS = `#version 300 es
precision highp float;
in vec3 vpos;
uniform vec3 color;
uniform bool lit;
out vec4 outColor;
void main() {
  if (!lit) { outColor = vec4(color, 1.0); return; }
  vec3 n = normalize(cross(dFdx(vpos), dFdy(vpos)));
  float l = 0.25 + 0.75 * abs(dot(n, normalize(vec3(0.35, 0.55, 1.0))));
  outColor = vec4(color * l, 1.0);
}`;

  function compile(gl, type, src) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  }

  function multiply(a, b) { // column-major 4x4: a * b
    const o = new Float32Array(16);
    for (let c = 0; c < 4; c++)
      for (let r = 0; r < 4; r++) {
        let s = 0;
        for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
        o[c * 4 + r] = s;
      }
    return o;
  }

  function rotX(t) { const c = Math.cos(t), s = Math.sin(t); return new Float32Array([1, 0, 0, 0, 0, c, s, 0, 0, -s, c, 0, 0, 0, 0, 1]); }
  function rotY(t) { const c = Math.cos(t), s = Math.sin(t); return new Float32Array([c, 0, -s, 0, 0, 1, 0, 0, s, 0, c, 0, 0, 0, 0, 1]); }
  function translate(z) { return new Float32Array([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, z, 1]); }
  function perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0]);
  }

  class MeshViewer {
    constructor(canvas) {
      this.canvas = canvas;
      this.gl = canvas.getContext("webgl2", { antialias: true });
      this.wireframe = false;
      this.azim = 0.6; this.elev = 0.4; this.dist = 3.0;
      this.faces = 0; this.ready = false;
      if (!this.gl) return;
      const gl = this.gl;
      const prog = gl.createProgram();
      gl.attachShader(prog, compile(gl, gl.VERTEX_SHADER, VS));
      gl.attachShader(prog, compile(gl, gl.FRAGMENT_SHADER, FS));
      gl.linkProgram(prog);
      if (!gl.getProgramParameter(prog, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(prog));
      this.prog = prog;
      this.loc = {
        pos: gl.getAttribLocation(prog, "pos"), mv: gl.getUniformLocation(prog, "mv"),
        proj: gl.getUniformLocation(prog, "proj"), color: gl.getUniformLocation(prog, "color"),
        lit: gl.getUniformLocation(prog, "lit"),
      };
      this.vao = gl.createVertexArray();
      this.vbuf = gl.createBuffer(); this.ibuf = gl.createBuffer(); this.ebuf = gl.createBuffer();
      this._orbit();
    }

    get supported() { return !!this.gl; }

    _orbit() {
      let drag = null;
      const c = this.canvas;
      c.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; c.setPointerCapture(e.pointerId); });
      c.addEventListener("pointerup", () => { drag = null; });
      c.addEventListener("pointermove", (e) => {
        if (!drag) return;
        this.azim += (e.clientX - drag[0]) * 0.01;
        this.elev = Math.max(-1.55, Math.min(1.55, this.elev + (e.clientY - drag[1]) * 0.01));
        drag = [e.clientX, e.clientY];
        this.draw();
      });
      c.addEventListener("wheel", (e) => {
        e.preventDefault();
        this.dist = Math.max(1.2, Math.min(12, this.dist * Math.exp(e.deltaY * 0.001)));
        this.draw();
      }, { passive: false });
    }

    show(buffer) {
      const head = new Uint32Array(buffer, 0, 2);
      const nv = head[0], nf = head[1];
      const q = new Int16Array(buffer, 8, nv * 3);
      const idx = new Uint32Array(buffer, 8 + Math.ceil(nv * 6 / 4) * 4, nf * 3);
      const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
      for (let i = 0; i < q.length; i++) { const a = i % 3; lo[a] = Math.min(lo[a], q[i]); hi[a] = Math.max(hi[a], q[i]); }
      const scale = 2 / Math.max(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2], 1);
      const pos = new Float32Array(q.length);
      for (let i = 0; i < q.length; i++) { const a = i % 3; pos[i] = (q[i] - (lo[a] + hi[a]) / 2) * scale; }
      const edges = new Uint32Array(nf * 6);
      for (let f = 0; f < nf; f++) {
        const a = idx[3 * f], b = idx[3 * f + 1], c = idx[3 * f + 2];
        edges.set([a, b, b, c, c, a], 6 * f);
      }
      this.faces = nf; this.vertices = nv;
      if (!this.gl) return;
      const gl = this.gl;
      gl.bindVertexArray(this.vao);
      gl.bindBuffer(gl.ARRAY_BUFFER, this.vbuf);
      gl.bufferData(gl.ARRAY_BUFFER, pos, gl.STATIC_DRAW);
      gl.enableVertexAttribArray(this.loc.pos);
      gl.vertexAttribPointer(this.loc.pos, 3, gl.FLOAT, false, 0, 0);
      gl.bindVertexArray(null);
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.ibuf);
      gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, idx, gl.STATIC_DRAW);
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.ebuf);
      gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, edges, gl.STATIC_DRAW);
      this.ready = true;
      this.draw();
    }

    setWireframe(on) { this.wireframe = on; this.draw(); }

    draw() {
      const gl = this.gl;
      if (!gl || !this.ready) return;
      const c = this.canvas;
      const w = c.clientWidth || c.width, h = c.clientHeight || c.height;
      if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
      gl.viewport(0, 0, c.width, c.height);
      gl.clearColor(1, 1, 1, 1);
      gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
      gl.enable(gl.DEPTH_TEST);
      gl.useProgram(this.prog);
      const mv = multiply(translate(-this.dist), multiply(rotX(this.elev), rotY(this.azim)));
      gl.uniformMatrix4fv(this.loc.mv, false, mv);
      gl.uniformMatrix4fv(this.loc.proj, false, perspective(0.8, c.width / c.height, 0.05, 50));
      gl.bindVertexArray(this.vao);
      gl.enable(gl.POLYGON_OFFSET_FILL);
      gl.polygonOffset(1, 1); // the wireframe's lines sit on the surface, not inside it
      gl.uniform1i(this.loc.lit, 1);
      gl.uniform3f(this.loc.color, 0.47, 0.59, 0.78);
      gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.ibuf);
      gl.drawElements(gl.TRIANGLES, this.faces * 3, gl.UNSIGNED_INT, 0);
      if (this.wireframe) {
        gl.uniform1i(this.loc.lit, 0);
        gl.uniform3f(this.loc.color, 0.1, 0.12, 0.2);
        gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, this.ebuf);
        gl.drawElements(gl.LINES, this.faces * 6, gl.UNSIGNED_INT, 0);
      }
      gl.bindVertexArray(null);
    }
  }

  window.MeshViewer = MeshViewer;
})();
