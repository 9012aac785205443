/* Fast path of bptdata.quality.measure_quality_numpy: the topology measures that tell a
 * modeller's mesh from a decimator's, in one sort and a few linear passes.
 *
 * Same results as the numpy reference, bit for bit: on the integer grid every normal, dot and
 * cross product is an exact integer in a double; the few rounded operations (sqrt, a product of
 * two norms, a quotient) are the same IEEE-754 operations in the same order (build with
 * -ffp-contract=off); angles are compared and binned by their cosines against the table the
 * caller passes (bptdata.quality.COS_DEG), never through acos. Returns None for input it does
 * not take (indices out of range, sizes beyond its keys): the caller runs numpy instead.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef int64_t i64;
typedef uint64_t u64;

typedef struct {
    u64 key;
    i64 h;
} Half;

static int half_cmp(const void *x, const void *y) {
    const Half *a = x, *b = y;
    if (a->key != b->key) return a->key < b->key ? -1 : 1;
    return (a->h > b->h) - (a->h < b->h); /* ties by index: numpy's stable argsort */
}

static int i64_cmp(const void *x, const void *y) {
    i64 a = *(const i64 *)x, b = *(const i64 *)y;
    return (a > b) - (a < b);
}

static int count_cmp_desc(const void *x, const void *y) {
    i64 a = *(const i64 *)x, b = *(const i64 *)y;
    return (a < b) - (a > b);
}

/* the whole degrees of an angle of cosine c: how many of cos(1..180 deg) are >= c, at most 179 */
static int degree_bin(double c, const double *cosdeg) {
    int lo = 0, hi = 180; /* count of j in 1..180 with -cosdeg[j] <= -c (ascending) */
    while (lo < hi) {
        int mid = (lo + hi) / 2;
        if (-cosdeg[mid + 1] <= -c) lo = mid + 1;
        else hi = mid;
    }
    return lo < 179 ? lo : 179;
}

/* share of the binned angles in the `modes` commonest bins (NaN when there are none) */
static double mode_share(const i64 *bins, i64 n, int modes) {
    if (n == 0) return NAN;
    i64 c[180];
    memcpy(c, bins, sizeof(c));
    qsort(c, 180, sizeof(i64), count_cmp_desc);
    i64 s = 0;
    for (int k = 0; k < modes; k++) s += c[k];
    return (double)s / (double)n;
}

typedef struct {
    double coplanar, quad, crease, smooth, concave, dmode;
    double right, sliver, cmode, axis, mirror, ring, regular;
} Quality;

static inline void cross3(const double *u, const double *w, double *out) {
    out[0] = u[1] * w[2] - u[2] * w[1];
    out[1] = u[2] * w[0] - u[0] * w[2];
    out[2] = u[0] * w[1] - u[1] * w[0];
}

static inline double dot3(const double *x, const double *y) {
    return x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
}

static inline void sub3(const int16_t *p, const int16_t *q, double *out) {
    for (int k = 0; k < 3; k++) out[k] = (double)p[k] - (double)q[k];
}

/* Returns 0, 1 for input it does not take, -1 out of memory. cosdeg: cos of 0..180 degrees;
 * lo, hi, rlo, rhi, sl: the table indices of the smooth bound, the crease bound, the right-angle
 * window and the sliver bound. */
static int quality(const int16_t *v, i64 nv, const int32_t *f, i64 nf, const double *cosdeg,
                   int lo_deg, int crease_deg, int right_tol, int sliver_deg, int modes,
                   int ring_min, int ring_half, Quality *q) {
    int rc = -1;
    i64 nh = 3 * nf;
    Half *hs = malloc((size_t)nh * sizeof(Half));
    double *nrm = malloc((size_t)(3 * nf) * sizeof(double)), *len = malloc((size_t)nf * sizeof(double));
    unsigned char *in_quad = calloc((size_t)nf, 1), *bnd = calloc((size_t)nv, 1);
    i64 *val = calloc((size_t)nv, sizeof(i64)), *keys = malloc((size_t)nv * sizeof(i64));
    i64 dbins[180] = {0}, cbins[180] = {0};
    if (!hs || !nrm || !len || !in_quad || !bnd || !val || !keys) goto done;
    for (i64 k = 0; k < nh; k++)
        if (f[k] < 0 || f[k] >= nv) {
            rc = 1;
            goto done;
        }
    for (i64 j = 0; j < nf; j++) {
        double u[3], w[3], *n = nrm + 3 * j;
        sub3(v + 3 * f[3 * j + 1], v + 3 * f[3 * j], u);
        sub3(v + 3 * f[3 * j + 2], v + 3 * f[3 * j], w);
        cross3(u, w, n);
        len[j] = sqrt(dot3(n, n));
        for (int c = 0; c < 3; c++) {
            i64 a = f[3 * j + c], b = f[3 * j + (c + 1) % 3];
            hs[3 * j + c].key = (u64)((a < b ? a : b) * nv + (a < b ? b : a));
            hs[3 * j + c].h = 3 * j + c;
        }
    }
    qsort(hs, (size_t)nh, sizeof(Half), half_cmp);
    /* unique edges: valence and boundary (edges without exactly two faces) */
    for (i64 i = 0; i < nh;) {
        i64 e = i;
        while (e < nh && hs[e].key == hs[i].key) e++;
        i64 a = (i64)(hs[i].key / (u64)nv), b = (i64)(hs[i].key % (u64)nv);
        val[a]++;
        val[b]++;
        if (e - i != 2) bnd[a] = bnd[b] = 1;
        i = e;
    }
    const double c_lo = cosdeg[lo_deg], c_hi = cosdeg[crease_deg];
    i64 pairs = 0, coplanar = 0, good = 0, crease = 0, smooth = 0, bent = 0, concave = 0, nd = 0;
    for (i64 i = 0; i + 1 < nh; i++) {
        if (hs[i].key != hs[i + 1].key) continue;
        if ((i > 0 && hs[i - 1].key == hs[i].key) || (i + 2 < nh && hs[i + 2].key == hs[i].key))
            continue;
        pairs++;
        i64 h1 = hs[i].h, h2 = hs[i + 1].h, f1 = h1 / 3, f2 = h2 / 3;
        int j1 = (int)(h1 % 3), j2 = (int)(h2 % 3);
        i64 a = f[3 * f1 + j1], b = f[3 * f1 + (j1 + 1) % 3];
        i64 d1 = f[3 * f1 + (j1 + 2) % 3], d2 = f[3 * f2 + (j2 + 2) % 3];
        const double *n1 = nrm + 3 * f1, *n2 = nrm + 3 * f2;
        double t[3], e[3], ta[3], tb[3], ca[3], cb[3];
        sub3(v + 3 * d2, v + 3 * a, t);
        double side = dot3(t, n1);
        int cop = side == 0;
        coplanar += cop;
        sub3(v + 3 * d2, v + 3 * d1, e);
        sub3(v + 3 * a, v + 3 * d1, ta);
        sub3(v + 3 * b, v + 3 * d1, tb);
        cross3(e, ta, ca);
        cross3(e, tb, cb);
        if (cop && dot3(ca, cb) < 0) in_quad[f1] = in_quad[f2] = 1;
        int oriented = f[3 * f2 + j2] == b;
        int ok = len[f1] > 0 && len[f2] > 0;
        if (ok) {
            double cs = dot3(n1, n2) / (len[f1] * len[f2]);
            if (!oriented) cs = -cs;
            good++;
            crease += cs < c_hi;
            if (cs <= c_lo) {
                smooth += cs >= c_hi;
                dbins[degree_bin(cs, cosdeg)]++;
                nd++;
            }
        }
        if (oriented && ok && !cop) {
            bent++;
            concave += side > 0;
        }
    }
    i64 quads = 0;
    for (i64 j = 0; j < nf; j++) quads += in_quad[j];
    q->coplanar = pairs ? (double)coplanar / (double)pairs : NAN;
    q->quad = pairs ? (double)quads / (double)nf : 0.0;
    q->crease = good ? (double)crease / (double)good : NAN;
    q->smooth = good ? (double)smooth / (double)good : NAN;
    q->dmode = pairs ? mode_share(dbins, nd, modes) : NAN;
    q->concave = bent ? (double)concave / (double)bent : NAN;
    /* triangle corners: corner c lies between edge c (c -> c+1) and the reversed edge c-1 */
    const double r_lo = cosdeg[90 - right_tol], r_hi = cosdeg[90 + right_tol];
    const double s_cos = cosdeg[sliver_deg];
    i64 okf = 0, right = 0, sliver = 0, nc = 0, area = 0, axis = 0;
    for (i64 j = 0; j < nf; j++) {
        double ed[3][3], ln[3], lens[3], cs[3];
        for (int c = 0; c < 3; c++) {
            sub3(v + 3 * f[3 * j + (c + 1) % 3], v + 3 * f[3 * j + c], ed[c]);
            ln[c] = sqrt(dot3(ed[c], ed[c]));
        }
        int ok = 1;
        for (int c = 0; c < 3; c++) {
            lens[c] = ln[c] * ln[(c + 2) % 3];
            ok &= lens[c] > 0;
        }
        const double *n = nrm + 3 * j;
        int zero = (n[0] == 0) + (n[1] == 0) + (n[2] == 0);
        area += zero < 3;
        axis += zero == 2;
        if (!ok) continue;
        okf++;
        int r = 0, s = 0;
        for (int c = 0; c < 3; c++) {
            cs[c] = -dot3(ed[c], ed[(c + 2) % 3]) / lens[c];
            r |= cs[c] > r_hi && cs[c] < r_lo;
            s |= cs[c] > s_cos;
            cbins[degree_bin(cs[c], cosdeg)]++;
        }
        nc += 3;
        right += r;
        sliver += s;
    }
    q->right = okf ? (double)right / (double)okf : NAN;
    q->sliver = okf ? (double)sliver / (double)okf : NAN;
    q->cmode = okf ? mode_share(cbins, nc, modes) : NAN;
    q->axis = okf ? (double)axis / (double)(area > 0 ? area : 1) : 0.0;
    /* mirror images about the bounding box's mid-plane, per axis */
    const i64 span = (i64)1 << 16;
    int16_t mn[3], mx[3];
    for (int k = 0; k < 3; k++) mn[k] = mx[k] = v[k];
    for (i64 i = 0; i < nv; i++)
        for (int k = 0; k < 3; k++) {
            if (v[3 * i + k] < mn[k]) mn[k] = v[3 * i + k];
            if (v[3 * i + k] > mx[k]) mx[k] = v[3 * i + k];
        }
    for (i64 i = 0; i < nv; i++)
        keys[i] = ((i64)v[3 * i] * span + v[3 * i + 1]) * span + v[3 * i + 2];
    qsort(keys, (size_t)nv, sizeof(i64), i64_cmp);
    double best = 0.0;
    for (int ax = 0; ax < 3; ax++) {
        i64 hit = 0;
        for (i64 i = 0; i < nv; i++) {
            i64 m[3] = {v[3 * i], v[3 * i + 1], v[3 * i + 2]};
            m[ax] = (i64)mn[ax] + (i64)mx[ax] - m[ax];
            i64 k = (m[0] * span + m[1]) * span + m[2];
            hit += bsearch(&k, keys, (size_t)nv, sizeof(i64), i64_cmp) != NULL;
        }
        double share = (double)hit / (double)nv;
        if (share > best) best = share;
    }
    q->mirror = best;
    /* crowded coordinate planes: h[L] >= ring_min and 3 h[L] > the sum of h over L +- half */
    best = 0.0;
    for (int ax = 0; ax < 3; ax++) {
        i64 nl = (i64)mx[ax] - (i64)mn[ax] + 1;
        i64 *h = calloc((size_t)nl, sizeof(i64));
        if (!h) goto done;
        for (i64 i = 0; i < nv; i++) h[v[3 * i + ax] - mn[ax]]++;
        i64 on = 0;
        for (i64 L = 0; L < nl; L++) {
            if (h[L] < ring_min) continue;
            i64 wsum = 0;
            for (i64 k = L - ring_half; k <= L + ring_half; k++)
                if (k >= 0 && k < nl) wsum += h[k];
            if (3 * h[L] > wsum) on += h[L];
        }
        free(h);
        double share = (double)on / (double)nv;
        if (share > best) best = share;
    }
    q->ring = best;
    i64 inner = 0, reg = 0;
    for (i64 i = 0; i < nv; i++) {
        if (bnd[i] || val[i] == 0) continue;
        inner++;
        reg += val[i] >= 5 && val[i] <= 7;
    }
    q->regular = inner ? (double)reg / (double)inner : NAN;
    rc = 0;
done:
    free(hs);
    free(nrm);
    free(len);
    free(in_quad);
    free(bnd);
    free(val);
    free(keys);
    return rc;
}

static int get_buf(PyObject *obj, Py_buffer *view, Py_ssize_t itemsize, Py_ssize_t group,
                   const char *what) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    if (view->itemsize != itemsize || view->len % (group * itemsize) != 0) {
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous buffer of %d-byte items", what,
                     (int)itemsize);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static PyObject *py_quality(PyObject *self, PyObject *args) {
    PyObject *vobj, *fobj, *cobj;
    int lo_deg, crease_deg, right_tol, sliver_deg, modes, ring_min, ring_half;
    if (!PyArg_ParseTuple(args, "OOOiiiiiii", &vobj, &fobj, &cobj, &lo_deg, &crease_deg,
                          &right_tol, &sliver_deg, &modes, &ring_min, &ring_half))
        return NULL;
    if (lo_deg < 0 || crease_deg > 180 || right_tol < 0 || right_tol > 90 || sliver_deg < 0 ||
        sliver_deg > 180 || modes < 1 || modes > 180 || ring_half < 0 || ring_half > 1000) {
        PyErr_SetString(PyExc_ValueError, "quality: an angle outside 0..180 degrees");
        return NULL;
    }
    Py_buffer vb, fb, cb;
    if (get_buf(vobj, &vb, 2, 3, "vertices") < 0) return NULL;
    if (get_buf(fobj, &fb, 4, 3, "faces") < 0) {
        PyBuffer_Release(&vb);
        return NULL;
    }
    if (get_buf(cobj, &cb, 8, 181, "cos table") < 0) {
        PyBuffer_Release(&vb);
        PyBuffer_Release(&fb);
        return NULL;
    }
    i64 nv = vb.len / 6, nf = fb.len / 12;
    Quality m;
    int rc = 1;
    if (cb.len == 181 * 8 && nv > 0 && nf > 0 && nv < ((i64)1 << 31) && nf < ((i64)1 << 31)) {
        Py_BEGIN_ALLOW_THREADS
        rc = quality((const int16_t *)vb.buf, nv, (const int32_t *)fb.buf, nf,
                     (const double *)cb.buf, lo_deg, crease_deg, right_tol, sliver_deg, modes,
                     ring_min, ring_half, &m);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&vb);
    PyBuffer_Release(&fb);
    PyBuffer_Release(&cb);
    if (rc < 0) return PyErr_NoMemory();
    if (rc > 0) Py_RETURN_NONE;
    return Py_BuildValue(
        "{sdsdsdsdsdsdsdsdsdsdsdsdsd}", "coplanar_pair_share", m.coplanar, "quad_pair_share", m.quad,
        "crease_share", m.crease, "smooth_share", m.smooth, "concave_share", m.concave,
        "dihedral_mode_share", m.dmode, "right_angle_share", m.right, "sliver_share", m.sliver,
        "corner_mode_share", m.cmode, "axis_normal_share", m.axis, "mirror_share", m.mirror,
        "ring_share", m.ring, "valence_regular_share", m.regular);
}

static PyMethodDef methods[] = {
    {"quality", py_quality, METH_VARARGS,
     "quality(vertices, faces, cos_deg, smooth_lo, crease, right_tol, sliver, modes, ring_min,\n"
     "ring_half) "
     "-> dict of bptdata.quality's measures or None (input not taken); vertices (V, 3) int16,\n"
     "faces (F, 3) int32, cos_deg (181,) float64, C-contiguous; angles in whole degrees."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_quality",
    "C fast path of bptdata.quality's measures (same results as numpy).", -1, methods,
};

PyMODINIT_FUNC PyInit__quality(void) { return PyModule_Create(&module); }
