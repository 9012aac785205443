/* Fast path of bptdata.neardup: the signature of a quantized mesh (surface samples, cells,
 * clusters, MinHash sketches) and the exact check between parts, in batches.
 *
 * Same results as the numpy reference, bit for bit: the samples and cells are the same
 * IEEE-754 operations in the same order (build with -ffp-contract=off), the canonical frames
 * are decided from exact integer moments and one sqrt, the permutation ranking is an integer
 * cost, and the hash tables come from the caller. The grid sizes are fixed here; the caller
 * checks they equal bptdata.neardup's (`grid()`).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef int64_t i64;
typedef uint64_t u64;
typedef uint32_t u32;

#define VX 32 /* neardup.VOXELS */
#define NCELL (VX * VX * VX)
#define CO 16 /* neardup.COARSE */
#define NCO (CO * CO * CO)
#define NH 100 /* neardup.HASHES */
#define NP 48  /* signed permutations */

typedef struct {
    int order[NP][3];
    int flip[NP][3];
} Perms;

/* ---- surface samples and their cells -------------------------------------------------- */

/* The grid's box over lo..hi: each axis at least `thin` of the longest, centred. */
static void grid_box(const double *lo, const double *hi, double thin, double *org, double *ext) {
    double big = hi[0] - lo[0];
    for (int k = 1; k < 3; k++)
        if (hi[k] - lo[k] > big) big = hi[k] - lo[k];
    big = thin * (big > 1e-12 ? big : 1e-12);
    for (int k = 0; k < 3; k++) {
        ext[k] = hi[k] - lo[k] > big ? hi[k] - lo[k] : big;
        org[k] = lo[k] - (ext[k] - (hi[k] - lo[k])) * 0.5;
    }
}

/* The cells (VX**3 grid index) of `count` area-stratified samples on the faces `fidx` (n of
 * them) of vertices `v`, in the box lo..hi; -1 when no face has area, -2 out of memory. */
static int sample_cells(const double *v, const i64 *faces, const i64 *fidx, i64 n, int count,
                        const double *lo, const double *hi, double thin, i64 *cells) {
    double *cum = malloc((size_t)(n > 0 ? n : 1) * sizeof(double));
    if (!cum) return -2;
    double total = 0.0;
    for (i64 i = 0; i < n; i++) {
        const i64 *f = faces + 3 * fidx[i];
        const double *a = v + 3 * f[0], *b = v + 3 * f[1], *c = v + 3 * f[2];
        double e1[3] = {b[0] - a[0], b[1] - a[1], b[2] - a[2]};
        double e2[3] = {c[0] - a[0], c[1] - a[1], c[2] - a[2]};
        double x = e1[1] * e2[2] - e1[2] * e2[1];
        double y = e1[2] * e2[0] - e1[0] * e2[2];
        double z = e1[0] * e2[1] - e1[1] * e2[0];
        total += sqrt(x * x + y * y + z * z);
        cum[i] = total;
    }
    if (n == 0 || !(total > 0)) {
        free(cum);
        return -1;
    }
    double org[3], ext[3];
    grid_box(lo, hi, thin, org, ext);
    const double g = 1.32471795724474602596, g2 = g * g;
    i64 face = 0;
    for (int i = 0; i < count; i++) {
        double at = ((double)i + 0.5) / (double)count * total;
        while (face < n - 1 && cum[face] <= at) face++;
        double r = (double)(i + 1);
        double u = 0.5 + r / g, w = 0.5 + r / g2;
        u -= floor(u), w -= floor(w); /* numpy's % 1.0 on positive values, exactly */
        if (u + w > 1.0) {
            u = 1.0 - u;
            w = 1.0 - w;
        }
        const i64 *f = faces + 3 * fidx[face];
        const double *a = v + 3 * f[0], *b = v + 3 * f[1], *c = v + 3 * f[2];
        i64 q[3];
        for (int k = 0; k < 3; k++) {
            double p = a[k] + u * (b[k] - a[k]) + w * (c[k] - a[k]);
            double t = (p - org[k]) / ext[k] * VX;
            t = t < 0 ? 0 : (t > VX - 1 ? VX - 1 : t);
            q[k] = (i64)t;
        }
        cells[i] = (q[0] * VX + q[1]) * VX + q[2];
    }
    free(cum);
    return 0;
}

static void face_box(const double *v, const i64 *faces, const i64 *fidx, i64 n, double *lo,
                     double *hi) {
    for (int k = 0; k < 3; k++) lo[k] = INFINITY, hi[k] = -INFINITY;
    for (i64 i = 0; i < n; i++)
        for (int j = 0; j < 3; j++) {
            const double *p = v + 3 * faces[3 * fidx[i] + j];
            for (int k = 0; k < 3; k++) {
                if (p[k] < lo[k]) lo[k] = p[k];
                if (p[k] > hi[k]) hi[k] = p[k];
            }
        }
}

/* 26-connected clusters of occupied cells, numbered 1.. in raster order of their first cell
 * (as scipy.ndimage.label numbers them); returns their count. The walk runs on a grid padded
 * by one cell, so a neighbour needs no bounds check. */
#define PD (VX + 2)
static int label_cells(const unsigned char *occ, uint16_t *label, uint16_t *stack) {
    unsigned char pad[PD * PD * PD];
    uint16_t plab[PD * PD * PD];
    int nb[26], m = 0;
    for (int dx = -1; dx <= 1; dx++)
        for (int dy = -1; dy <= 1; dy++)
            for (int dz = -1; dz <= 1; dz++)
                if (dx || dy || dz) nb[m++] = (dx * PD + dy) * PD + dz;
    memset(pad, 0, sizeof(pad));
    memset(plab, 0, sizeof(plab));
    for (int x = 0; x < VX; x++)
        for (int y = 0; y < VX; y++)
            memcpy(pad + ((x + 1) * PD + y + 1) * PD + 1, occ + (x * VX + y) * VX, VX);
    int n = 0;
    for (int c = 0; c < NCELL; c++) {
        if (!occ[c]) continue;
        int s = ((c / (VX * VX) + 1) * PD + c / VX % VX + 1) * PD + c % VX + 1;
        if (plab[s]) continue;
        plab[s] = (uint16_t)++n;
        int top = 0;
        stack[top++] = (uint16_t)s;
        while (top) {
            int q = stack[--top];
            for (int k = 0; k < 26; k++) {
                int d = q + nb[k];
                if (pad[d] && !plab[d]) {
                    plab[d] = (uint16_t)n;
                    stack[top++] = (uint16_t)d;
                }
            }
        }
    }
    for (int x = 0; x < VX; x++)
        for (int y = 0; y < VX; y++)
            memcpy(label + (x * VX + y) * VX, plab + ((x + 1) * PD + y + 1) * PD + 1,
                   VX * sizeof(uint16_t));
    return n;
}

/* ---- sketches ------------------------------------------------------------------------- */

static int row_cmp(const void *x, const void *y) {
    const u32 *a = x, *b = y;
    for (int k = 0; k < NH; k++)
        if (a[k] != b[k]) return a[k] < b[k] ? -1 : 1;
    return 0;
}

/* The distinct canonical-frame sketches of sorted cells (k of them) with proportions asp, as
 * rows of NH uint32 into out (room for NP rows); returns their count. */
static int sketch_part(const i64 *cells, i64 k, const float *asp, double amb, const Perms *pm,
                       const u64 *hash, u32 *out) {
    i64 s2[3] = {0, 0, 0}, s3[3] = {0, 0, 0};
    unsigned char grown[NCO];
    memset(grown, 0, sizeof(grown));
    for (i64 i = 0; i < k; i++) {
        int c[3] = {(int)(cells[i] / (VX * VX)), (int)(cells[i] / VX % VX), (int)(cells[i] % VX)};
        for (int j = 0; j < 3; j++) {
            i64 e = 2 * c[j] - (VX - 1);
            s2[j] += e * e;
            s3[j] += e * e * e;
        }
        int q[3] = {c[0] * CO / VX, c[1] * CO / VX, c[2] * CO / VX};
        for (int dx = -1; dx <= 1; dx++)
            for (int dy = -1; dy <= 1; dy++)
                for (int dz = -1; dz <= 1; dz++) {
                    int X = q[0] + dx, Y = q[1] + dy, Z = q[2] + dz;
                    if (X < 0 || Y < 0 || Z < 0 || X >= CO || Y >= CO || Z >= CO) continue;
                    grown[(X * CO + Y) * CO + Z] = 1;
                }
    }
    int gxyz[NCO][3]; /* the grown coarse cells */
    int ng = 0;
    for (int c = 0; c < NCO; c++)
        if (grown[c]) gxyz[ng][0] = c / (CO * CO), gxyz[ng][1] = c / CO % CO, gxyz[ng++][2] = c % CO;
    double skew[3], v[3];
    for (int j = 0; j < 3; j++) {
        double m2 = (double)s2[j] / (double)k, m3 = (double)s3[j] / (double)k;
        skew[j] = m3 / (m2 * sqrt(m2));
        v[j] = (double)asp[j] + 1e-6;
    }
    int rows = 0;
    for (int p = 0; p < NP; p++) {
        const int *o = pm->order[p], *f = pm->flip[p];
        if (!(v[o[1]] <= v[o[0]] * (1.0 + amb) && v[o[2]] <= v[o[1]] * (1.0 + amb))) continue;
        int ok = 1;
        for (int j = 0; j < 3; j++) ok &= f[j] ? skew[o[j]] < amb : skew[o[j]] > -amb;
        if (!ok) continue;
        u32 *row = out + (i64)rows * NH;
        for (int h = 0; h < NH; h++) row[h] = 0xFFFFFFFFu;
        for (int i = 0; i < ng; i++) {
            const int *xyz = gxyz[i];
            int t[3];
            for (int j = 0; j < 3; j++) t[j] = f[j] ? CO - 1 - xyz[o[j]] : xyz[o[j]];
            u64 h = hash[(t[0] * CO + t[1]) * CO + t[2]];
            u32 val = (u32)((h / NH) & 0xFFFFFFFFu);
            int slot = (int)(h % NH);
            if (val < row[slot]) row[slot] = val;
        }
        rows++;
    }
    qsort(out, (size_t)rows, NH * sizeof(u32), row_cmp);
    int m = 0;
    for (int r = 0; r < rows; r++)
        if (m == 0 || row_cmp(out + (i64)(m - 1) * NH, out + (i64)r * NH) != 0) {
            if (m != r) memcpy(out + (i64)m * NH, out + (i64)r * NH, NH * sizeof(u32));
            m++;
        }
    return m;
}

/* One part as a Python tuple (cells bytes uint16, sketches bytes uint32, aspect bytes float32)
 * from the sample cells of its box lo..hi; NULL on error. */
static PyObject *make_part(const i64 *samples, int count, const double *lo, const double *hi,
                           double amb, const Perms *pm, const u64 *hash) {
    i64 k = 0;
    unsigned char occ[NCELL];
    memset(occ, 0, sizeof(occ));
    i64 *cells = malloc((size_t)count * sizeof(i64)); /* at most one cell per sample */
    uint16_t *c16 = malloc((size_t)count * sizeof(uint16_t));
    u32 *sk = malloc((size_t)NP * NH * sizeof(u32));
    if (!cells || !c16 || !sk) {
        free(cells), free(c16), free(sk);
        return PyErr_NoMemory();
    }
    for (int i = 0; i < count; i++) occ[samples[i]] = 1;
    for (int c = 0; c < NCELL; c++)
        if (occ[c]) c16[k] = (uint16_t)c, cells[k++] = c;
    double ext[3], big;
    for (int j = 0; j < 3; j++) ext[j] = hi[j] - lo[j];
    big = ext[0] > ext[1] ? ext[0] : ext[1];
    big = big > ext[2] ? big : ext[2];
    big = big > 1e-12 ? big : 1e-12;
    float asp[3];
    for (int j = 0; j < 3; j++) asp[j] = (float)(ext[j] / big);
    int rows = sketch_part(cells, k, asp, amb, pm, hash, sk);
    PyObject *out = Py_BuildValue("(y#y#y#)", (const char *)c16, (Py_ssize_t)(k * 2),
                                  (const char *)sk, (Py_ssize_t)rows * NH * 4, (const char *)asp,
                                  (Py_ssize_t)12);
    free(cells), free(c16), free(sk);
    return out;
}

typedef struct {
    i64 count;
    int label;
} Share;

static int share_cmp(const void *x, const void *y) {
    const Share *a = x, *b = y;
    if (a->count != b->count) return a->count > b->count ? -1 : 1;
    return (a->label > b->label) - (a->label < b->label);
}

static int int_cmp(const void *x, const void *y) {
    int a = *(const int *)x, b = *(const int *)y;
    return (a > b) - (a < b);
}

static int get_buf(PyObject *obj, Py_buffer *view, Py_ssize_t itemsize, const char *what) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    if (view->itemsize != itemsize) {
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous buffer of %d-byte items", what,
                     (int)itemsize);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static int read_perms(PyObject *obj, Perms *pm) {
    Py_buffer b;
    if (get_buf(obj, &b, 8, "perms") < 0) return -1;
    if (b.len != NP * 6 * 8) {
        PyBuffer_Release(&b);
        PyErr_SetString(PyExc_ValueError, "perms must be (48, 6) int64");
        return -1;
    }
    const i64 *t = b.buf;
    for (int p = 0; p < NP; p++)
        for (int j = 0; j < 3; j++) {
            pm->order[p][j] = (int)t[6 * p + j];
            pm->flip[p][j] = (int)t[6 * p + 3 + j];
        }
    PyBuffer_Release(&b);
    return 0;
}

static PyObject *py_signature(PyObject *self, PyObject *args) {
    PyObject *vobj, *fobj, *hobj, *pobj;
    int count, max_parts;
    double min_share, amb, thin;
    if (!PyArg_ParseTuple(args, "OOidiOOdd", &vobj, &fobj, &count, &min_share, &max_parts, &hobj,
                          &pobj, &amb, &thin))
        return NULL;
    Perms pm;
    if (count < 1 || max_parts < 1 || read_perms(pobj, &pm) < 0) {
        if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "signature: bad count");
        return NULL;
    }
    Py_buffer vb, fb, hb;
    if (get_buf(vobj, &vb, 8, "vertices") < 0) return NULL;
    if (get_buf(fobj, &fb, 8, "faces") < 0) {
        PyBuffer_Release(&vb);
        return NULL;
    }
    if (get_buf(hobj, &hb, 8, "cell hash") < 0) {
        PyBuffer_Release(&vb);
        PyBuffer_Release(&fb);
        return NULL;
    }
    if (hb.len != NCO * 8 || vb.len % 24 || fb.len % 24) {
        PyErr_SetString(PyExc_ValueError, "signature: (V, 3), (F, 3) and (COARSE**3,) wanted");
        PyBuffer_Release(&vb);
        PyBuffer_Release(&fb);
        PyBuffer_Release(&hb);
        return NULL;
    }
    const double *v = vb.buf;
    const i64 *faces = fb.buf;
    const u64 *hash = hb.buf;
    i64 nv = vb.len / 24, nf = fb.len / 24;
    PyObject *result = NULL, *parts = NULL;
    i64 *fidx = malloc((size_t)(nf > 0 ? nf : 1) * sizeof(i64));
    i64 *flab = malloc((size_t)(nf > 0 ? nf : 1) * sizeof(i64));
    i64 *samples = malloc((size_t)count * sizeof(i64));
    uint16_t *label = malloc(NCELL * sizeof(uint16_t)), *stack = malloc(NCELL * sizeof(uint16_t));
    unsigned char *occ = calloc(NCELL, 1);
    if (!fidx || !flab || !samples || !label || !stack || !occ) {
        PyErr_NoMemory();
        goto done;
    }
    for (i64 i = 0; i < nf; i++) {
        fidx[i] = i;
        for (int j = 0; j < 3; j++)
            if (faces[3 * i + j] < 0 || faces[3 * i + j] >= nv) {
                PyErr_SetString(PyExc_IndexError, "signature: a face index out of range");
                goto done;
            }
    }
    double lo[3], hi[3];
    for (int k = 0; k < 3; k++) lo[k] = INFINITY, hi[k] = -INFINITY;
    for (i64 i = 0; i < nv; i++)
        for (int k = 0; k < 3; k++) {
            if (v[3 * i + k] < lo[k]) lo[k] = v[3 * i + k];
            if (v[3 * i + k] > hi[k]) hi[k] = v[3 * i + k];
        }
    int rc = nf > 0 ? sample_cells(v, faces, fidx, nf, count, lo, hi, thin, samples) : -1;
    if (rc == -2) {
        PyErr_NoMemory();
        goto done;
    }
    if (rc == -1) {
        result = Py_None;
        Py_INCREF(result);
        goto done;
    }
    parts = PyList_New(0);
    if (!parts) goto done;
    PyObject *p = make_part(samples, count, lo, hi, amb, &pm, hash);
    if (!p || PyList_Append(parts, p) < 0) {
        Py_XDECREF(p);
        goto done;
    }
    Py_DECREF(p);
    for (int i = 0; i < count; i++) occ[samples[i]] = 1;
    int n = label_cells(occ, label, stack);
    if (n > 1) { /* a kit scene: each large cluster also alone, in its own frame */
        Share *sh = calloc((size_t)n, sizeof(Share));
        if (!sh) {
            PyErr_NoMemory();
            goto done;
        }
        for (int c = 0; c < n; c++) sh[c].label = c;
        for (int i = 0; i < count; i++) sh[label[samples[i]] - 1].count++;
        qsort(sh, (size_t)n, sizeof(Share), share_cmp);
        int big[64], nbig = 0;
        for (int c = 0; c < n && c < max_parts && nbig < 64; c++)
            if ((double)sh[c].count / (double)count >= min_share) big[nbig++] = sh[c].label;
        free(sh);
        if (nbig > 1) {
            qsort(big, (size_t)nbig, sizeof(int), int_cmp);
            double org[3], ext[3];
            grid_box(lo, hi, thin, org, ext);
            for (i64 i = 0; i < nf; i++) { /* each face's cluster: the cell of its centroid */
                i64 q[3];
                for (int k = 0; k < 3; k++) {
                    const i64 *f = faces + 3 * i;
                    double m = (v[3 * f[0] + k] + v[3 * f[1] + k] + v[3 * f[2] + k]) / 3.0;
                    double t = (m - org[k]) / ext[k] * VX;
                    t = t < 0 ? 0 : (t > VX - 1 ? VX - 1 : t);
                    q[k] = (i64)t;
                }
                flab[i] = label[(q[0] * VX + q[1]) * VX + q[2]];
            }
            for (int b = 0; b < nbig; b++) {
                i64 m = 0;
                for (i64 i = 0; i < nf; i++)
                    if (flab[i] == big[b] + 1) fidx[m++] = i;
                double plo[3], phi[3];
                face_box(v, faces, fidx, m, plo, phi);
                rc = m > 0 ? sample_cells(v, faces, fidx, m, count, plo, phi, thin, samples) : -1;
                if (rc == -2) {
                    PyErr_NoMemory();
                    goto done;
                }
                if (rc == -1) continue; /* no face of area in the cluster */
                p = make_part(samples, count, plo, phi, amb, &pm, hash);
                if (!p || PyList_Append(parts, p) < 0) {
                    Py_XDECREF(p);
                    goto done;
                }
                Py_DECREF(p);
            }
        }
    }
    result = parts;
    parts = NULL;
done:
    Py_XDECREF(parts);
    free(fidx), free(flab), free(samples), free(label), free(stack), free(occ);
    PyBuffer_Release(&vb);
    PyBuffer_Release(&fb);
    PyBuffer_Release(&hb);
    return result;
}

/* ---- the exact check ------------------------------------------------------------------ */

/* a part's cells as bit rows: bit z of row x * VX + y */
static void to_bits(const uint16_t *c, i64 n, u32 *g) {
    memset(g, 0, VX * VX * sizeof(u32));
    for (i64 i = 0; i < n; i++) g[c[i] / VX] |= (u32)1 << (c[i] % VX);
}

static void dilate(const u32 *g, u32 *out) {
    u32 t[VX * VX], s[VX * VX];
    for (int r = 0; r < VX * VX; r++) t[r] = g[r] | (g[r] << 1) | (g[r] >> 1);
    for (int x = 0; x < VX; x++)
        for (int y = 0; y < VX; y++) {
            u32 m = t[x * VX + y];
            if (y > 0) m |= t[x * VX + y - 1];
            if (y < VX - 1) m |= t[x * VX + y + 1];
            s[x * VX + y] = m;
        }
    for (int x = 0; x < VX; x++)
        for (int y = 0; y < VX; y++) {
            u32 m = s[x * VX + y];
            if (x > 0) m |= s[(x - 1) * VX + y];
            if (x < VX - 1) m |= s[(x + 1) * VX + y];
            out[x * VX + y] = m;
        }
}

typedef struct {
    i64 cost;
    int k;
} Rank;

static int rank_cmp(const void *x, const void *y) {
    const Rank *a = x, *b = y;
    if (a->cost != b->cost) return a->cost < b->cost ? -1 : 1;
    return (a->k > b->k) - (a->k < b->k);
}

static i64 popcount_and(const u32 *x, const u32 *y) {
    i64 n = 0;
    for (int r = 0; r < VX * VX; r++) { /* SWAR: no popcnt instruction assumed */
        u32 w = x[r] & y[r];
        w = w - ((w >> 1) & 0x55555555u);
        w = (w & 0x33333333u) + ((w >> 2) & 0x33333333u);
        n += (((w + (w >> 4)) & 0x0F0F0F0Fu) * 0x01010101u) >> 24;
    }
    return n;
}

/* similarity of parts a and b (see bptdata.neardup.similarity); abits and adil: a's cells and
 * a grown by a cell, as bit rows. Each shortlisted permutation turns b's cells into a's frame
 * (tb); precision counts them in a grown, recall counts a's cells in tb grown (growing commutes
 * with a signed permutation, so this is numpy's lookup of a in b grown, turned). */
static double similar(const uint16_t *a, i64 na, const uint16_t *b, i64 nb, const float *asa,
                      const float *asb, double stretch, double slack, int shortlist,
                      const Perms *pm, const int *align, int nalign, double align_from,
                      const u32 *abits,
                      const u32 *adil, unsigned char *work) {
    if (na == 0 || nb == 0) return 0.0;
    i64 am[3][VX], bm[3][VX];
    memset(am, 0, sizeof(am));
    memset(bm, 0, sizeof(bm));
    for (i64 i = 0; i < na; i++) am[0][a[i] / (VX * VX)]++, am[1][a[i] / VX % VX]++, am[2][a[i] % VX]++;
    for (i64 i = 0; i < nb; i++) bm[0][b[i] / (VX * VX)]++, bm[1][b[i] / VX % VX]++, bm[2][b[i] % VX]++;
    Rank r[NP];
    int m = 0;
    for (int p = 0; p < NP; p++) {
        const int *o = pm->order[p], *f = pm->flip[p];
        int out = 0;
        if (asa && asb)
            for (int j = 0; j < 3; j++) {
                double x = (double)asa[j] > 1e-3 ? (double)asa[j] : 1e-3;
                double y = (double)asb[o[j]] > 1e-3 ? (double)asb[o[j]] : 1e-3;
                out |= (y / x > stretch || x / y > stretch) && (y - x > slack || x - y > slack);
            }
        if (out) continue;
        i64 cost = 0;
        for (int j = 0; j < 3; j++)
            for (int t = 0; t < VX; t++) {
                i64 d = bm[o[j]][f[j] ? VX - 1 - t : t] * na - am[j][t] * nb;
                cost += d < 0 ? -d : d;
            }
        r[m].cost = cost, r[m].k = p, m++;
    }
    qsort(r, (size_t)m, sizeof(Rank), rank_cmp);
    double best = 0.0;
    u32 tb[VX * VX], tdil[VX * VX];
    unsigned char *bc[3] = {work, work + nb, work + 2 * nb}; /* b's coordinates */
    for (i64 i = 0; i < nb; i++)
        bc[0][i] = (unsigned char)(b[i] / (VX * VX)), bc[1][i] = (unsigned char)(b[i] / VX % VX),
        bc[2][i] = (unsigned char)(b[i] % VX);
    for (int s = 0; s < m && s < shortlist; s++) {
        const int *o = pm->order[r[s].k], *f = pm->flip[r[s].k];
        memset(tb, 0, sizeof(tb));
        { /* VX - 1 - c == c ^ (VX - 1) on 0..VX - 1 */
            const unsigned char *c0 = bc[o[0]], *c1 = bc[o[1]], *c2 = bc[o[2]];
            const int m0 = f[0] ? VX - 1 : 0, m1 = f[1] ? VX - 1 : 0, m2 = f[2] ? VX - 1 : 0;
            for (i64 i = 0; i < nb; i++)
                tb[(c0[i] ^ m0) * VX + (c1[i] ^ m1)] |= (u32)1 << (c2[i] ^ m2);
        }
        dilate(tb, tdil);
        i64 cnt = popcount_and(tb, tb);
        i64 hp = popcount_and(tb, adil), hr = popcount_and(abits, tdil);
        double precision = (double)hp / (double)cnt, recall = (double)hr / (double)na;
        double plain = 0.0;
        if (precision + recall > 0) {
            plain = 2 * precision * recall / (precision + recall);
            if (plain > best) best = plain;
        }
        if (nalign < 2 || plain < align_from) continue;
        /* each axis of b also slid or scaled onto a's where that fits the slice counts better */
        const unsigned char *src[3] = {bc[o[0]], bc[o[1]], bc[o[2]]};
        const int msk[3] = {f[0] ? VX - 1 : 0, f[1] ? VX - 1 : 0, f[2] ? VX - 1 : 0};
        int choice[3], any = 0;
        for (int j = 0; j < 3; j++) {
            i64 h[VX];
            for (int t = 0; t < VX; t++) h[t] = bm[o[j]][f[j] ? VX - 1 - t : t];
            i64 bestc = -1;
            choice[j] = 0;
            for (int q = 0; q < nalign; q++) {
                i64 mh[VX], c = 0;
                memset(mh, 0, sizeof(mh));
                for (int t = 0; t < VX; t++) mh[align[q * VX + t]] += h[t];
                for (int t = 0; t < VX; t++) {
                    i64 d = mh[t] * na - am[j][t] * nb;
                    c += d < 0 ? -d : d;
                }
                if (bestc < 0 || c < bestc) bestc = c, choice[j] = q;
            }
            any |= choice[j] != 0;
        }
        if (!any) continue;
        const int *t0 = align + choice[0] * VX, *t1 = align + choice[1] * VX,
                  *t2 = align + choice[2] * VX;
        memset(tb, 0, sizeof(tb));
        for (i64 i = 0; i < nb; i++)
            tb[t0[src[0][i] ^ msk[0]] * VX + t1[src[1][i] ^ msk[1]]] |= (u32)1
                                                                       << t2[src[2][i] ^ msk[2]];
        dilate(tb, tdil);
        cnt = popcount_and(tb, tb);
        hp = popcount_and(tb, adil), hr = popcount_and(abits, tdil);
        precision = (double)hp / (double)cnt, recall = (double)hr / (double)na;
        if (precision + recall > 0) {
            double fs = 2 * precision * recall / (precision + recall);
            if (fs > best) best = fs;
        }
    }
    return best;
}

static PyObject *py_similarities(PyObject *self, PyObject *args) {
    PyObject *cobj, *oobj, *aobj, *pobj, *permobj, *alobj;
    double stretch, slack, align_from;
    int shortlist, use_aspect;
    if (!PyArg_ParseTuple(args, "OOOOddiiOOd", &cobj, &oobj, &aobj, &pobj, &stretch, &slack,
                          &shortlist, &use_aspect, &permobj, &alobj, &align_from))
        return NULL;
    Perms pm;
    if (read_perms(permobj, &pm) < 0) return NULL;
    int align[16 * VX], nalign = 0;
    {
        Py_buffer lb;
        if (get_buf(alobj, &lb, 8, "alignments") < 0) return NULL;
        const i64 *t = lb.buf;
        int ok = lb.len % (8 * VX) == 0 && lb.len / (8 * VX) <= 16;
        for (i64 i = 0; ok && i < lb.len / 8; i++) ok = t[i] >= 0 && t[i] < VX;
        if (ok)
            for (i64 i = 0; i < lb.len / 8; i++) align[i] = (int)t[i];
        nalign = (int)(lb.len / (8 * VX));
        PyBuffer_Release(&lb);
        if (!ok) {
            PyErr_SetString(PyExc_ValueError, "alignments must be (O <= 16, VOXELS) in 0..VOXELS-1");
            return NULL;
        }
    }
    Py_buffer cb, ob, ab, pb;
    if (get_buf(cobj, &cb, 2, "cells") < 0) return NULL;
    if (get_buf(oobj, &ob, 8, "offsets") < 0) {
        PyBuffer_Release(&cb);
        return NULL;
    }
    if (get_buf(aobj, &ab, 4, "aspects") < 0) {
        PyBuffer_Release(&cb), PyBuffer_Release(&ob);
        return NULL;
    }
    if (get_buf(pobj, &pb, 8, "pairs") < 0) {
        PyBuffer_Release(&cb), PyBuffer_Release(&ob), PyBuffer_Release(&ab);
        return NULL;
    }
    const uint16_t *cells = cb.buf;
    const i64 *off = ob.buf, *pairs = pb.buf;
    const float *asp = ab.buf;
    i64 parts = ob.len / 8 - 1, npairs = pb.len / 16, ncells = cb.len / 2;
    PyObject *out = NULL;
    int bad = parts < 0 || ab.len != parts * 12 || pb.len % 16;
    for (i64 p = 0; !bad && p < parts; p++)
        bad = off[p] < 0 || off[p] > off[p + 1] || off[p + 1] > ncells;
    for (i64 i = 0; !bad && i < ncells; i++) bad = cells[i] >= NCELL;
    for (i64 i = 0; !bad && i < 2 * npairs; i++) bad = pairs[i] < 0 || pairs[i] >= parts;
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "similarities: offsets, aspects or pairs out of range");
        goto done;
    }
    i64 widest = 1;
    for (i64 p = 0; p < parts; p++)
        if (off[p + 1] - off[p] > widest) widest = off[p + 1] - off[p];
    unsigned char *work = malloc((size_t)(3 * widest));
    if (!work) {
        PyErr_NoMemory();
        goto done;
    }
    out = PyBytes_FromStringAndSize(NULL, (Py_ssize_t)npairs * 8);
    if (!out) {
        free(work);
        goto done;
    }
    double *score = (double *)PyBytes_AS_STRING(out);
    /* pairs arrive grouped by their first part: its grown grid is made once per run */
    i64 last_a = -1;
    u32 abits[VX * VX], adil[VX * VX];
    Py_BEGIN_ALLOW_THREADS
    for (i64 i = 0; i < npairs; i++) {
        i64 x = pairs[2 * i], y = pairs[2 * i + 1];
        if (x != last_a) {
            to_bits(cells + off[x], off[x + 1] - off[x], abits);
            dilate(abits, adil);
            last_a = x;
        }
        score[i] = similar(cells + off[x], off[x + 1] - off[x], cells + off[y],
                           off[y + 1] - off[y], use_aspect ? asp + 3 * x : NULL,
                           use_aspect ? asp + 3 * y : NULL, stretch, slack, shortlist, &pm, align, nalign,
                           align_from, abits, adil, work);
    }
    Py_END_ALLOW_THREADS
    free(work);
done:
    PyBuffer_Release(&cb), PyBuffer_Release(&ob), PyBuffer_Release(&ab), PyBuffer_Release(&pb);
    return out;
}

static PyObject *py_agreements(PyObject *self, PyObject *args) {
    PyObject *sobj, *pobj;
    if (!PyArg_ParseTuple(args, "OO", &sobj, &pobj)) return NULL;
    Py_buffer sb, pb;
    if (get_buf(sobj, &sb, 4, "sketches") < 0) return NULL;
    if (get_buf(pobj, &pb, 8, "pairs") < 0) {
        PyBuffer_Release(&sb);
        return NULL;
    }
    const u32 *sk = sb.buf;
    const i64 *pairs = pb.buf;
    i64 rows = sb.len / (4 * NH), npairs = pb.len / 16;
    PyObject *out = NULL;
    int bad = sb.len % (4 * NH) || pb.len % 16;
    for (i64 i = 0; !bad && i < 2 * npairs; i++) bad = pairs[i] < 0 || pairs[i] >= rows;
    if (bad) {
        PyErr_SetString(PyExc_ValueError, "agreements: (S, HASHES) sketches, pairs in range");
        goto done;
    }
    out = PyBytes_FromStringAndSize(NULL, (Py_ssize_t)npairs * 8);
    if (!out) goto done;
    i64 *count = (i64 *)PyBytes_AS_STRING(out);
    Py_BEGIN_ALLOW_THREADS
    for (i64 i = 0; i < npairs; i++) {
        const u32 *x = sk + pairs[2 * i] * NH, *y = sk + pairs[2 * i + 1] * NH;
        i64 n = 0;
        for (int h = 0; h < NH; h++) n += x[h] == y[h];
        count[i] = n;
    }
    Py_END_ALLOW_THREADS
done:
    PyBuffer_Release(&sb), PyBuffer_Release(&pb);
    return out;
}

static PyObject *py_grid(PyObject *self, PyObject *noargs) {
    return Py_BuildValue("(iii)", VX, CO, NH);
}

static PyMethodDef methods[] = {
    {"signature", py_signature, METH_VARARGS,
     "signature(vertices, faces, samples, min_share, max_parts, cell_hash, perms, ambiguous,\n"
     "thin)\n"
     "-> None (no face has area) or a list of (cells uint16 bytes, sketches uint32 bytes,\n"
     "aspect float32 bytes) per part; vertices (V, 3) float64, faces (F, 3) int64,\n"
     "cell_hash (COARSE**3,) uint64, perms (48, 6) int64 (axis order, flips), C-contiguous."},
    {"similarities", py_similarities, METH_VARARGS,
     "similarities(cells, offsets, aspects, pairs, max_stretch, slack, shortlist, use_aspect,\n"
     "perms, alignments, align_from)\n"
     "-> float64 bytes, one similarity per pair; cells uint16 (all parts' cells one after\n"
     "another), offsets (P + 1,) int64, aspects (P, 3) float32, pairs (M, 2) int64 part ids."},
    {"agreements", py_agreements, METH_VARARGS,
     "agreements(sketches, pairs) -> int64 bytes: how many hashes each pair of sketch rows\n"
     "shares; sketches (S, HASHES) uint32, pairs (M, 2) int64 row indices."},
    {"grid", py_grid, METH_NOARGS, "grid() -> (VOXELS, COARSE, HASHES) this build assumes."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_neardup",
    "C fast path of bptdata.neardup's signatures and exact check (same results as numpy).", -1,
    methods,
};

PyMODINIT_FUNC PyInit__neardup(void) { return PyModule_Create(&module); }
