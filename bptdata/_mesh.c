/* Fast paths of bptdata.quantize.preprocess and of bptdata.metrics' per-mesh measures, in C
 * (and the glTF header index of bptdata.io.precheck's face-count precheck, at the end).
 *
 * Same results as the numpy reference, bit for bit: the same IEEE-754 double operations in the
 * same order (build with -ffp-contract=off, no fast-math), numpy's pairwise summation reproduced
 * for every float sum (np_sum), the same sort orders (stable LSD radix sorts). The reference
 * pays numpy's per-call overhead some 150 times per mesh, which dominates on the small meshes
 * that make up most asset sets; here a mesh is a few linear passes and sorts.
 *
 * Each function returns None for input it does not take (non-finite coordinates, indices out
 * of range, sizes beyond its integer keys): the caller then runs the numpy reference, which
 * handles or reports those cases. No numpy C API: arrays come in through the buffer protocol
 * (C-contiguous, item size checked), results go out as bytearrays and Python numbers.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef int64_t i64;
typedef uint64_t u64;

/* ---------------------------------------------------------------- numpy's pairwise sum */

/* np.add.reduce of a contiguous float64 array (numpy's DOUBLE_pairwise_sum, from 0.0) */
static double np_sum(const double *a, i64 n) {
    if (n < 8) {
        double res = 0.;
        for (i64 i = 0; i < n; i++) res += a[i];
        return res;
    }
    if (n <= 128) {
        double r[8];
        i64 i;
        for (int j = 0; j < 8; j++) r[j] = a[j];
        for (i = 8; i < n - (n % 8); i += 8)
            for (int j = 0; j < 8; j++) r[j] += a[i + j];
        double res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) res += a[i];
        return res;
    }
    i64 n2 = n / 2;
    n2 -= n2 % 8;
    return np_sum(a, n2) + np_sum(a + n2, n - n2);
}

/* x.std() of numpy (ddof 0) given x.mean(); overwrites tmp (n doubles) */
static double np_std(const double *x, i64 n, double mean, double *tmp) {
    for (i64 i = 0; i < n; i++) {
        double d = x[i] - mean;
        tmp[i] = d * d;
    }
    return sqrt(np_sum(tmp, n) / (double)n);
}

/* ---------------------------------------------------------------- stable LSD radix sort */

/* sort keys ascending, carrying idx along (may be NULL); stable; keys <= maxkey.
 * Digits of 8 to 11 bits (by n), as few passes as maxkey needs, every digit's histogram from
 * one counting pass, passes where all keys share the digit skipped.
 * Returns 0, or -1 when out of memory. */
static int radix_sort(u64 *key, i64 *idx, i64 n, u64 maxkey) {
    if (n < 2) return 0;
    if (n <= 32) { /* insertion sort: stable */
        for (i64 i = 1; i < n; i++) {
            u64 k = key[i];
            i64 p = idx ? idx[i] : 0;
            i64 j = i - 1;
            while (j >= 0 && key[j] > k) {
                key[j + 1] = key[j];
                if (idx) idx[j + 1] = idx[j];
                j--;
            }
            key[j + 1] = k;
            if (idx) idx[j + 1] = p;
        }
        return 0;
    }
    int nbits = 0;
    while (nbits < 64 && (maxkey >> nbits) != 0) nbits++;
    if (nbits == 0) return 0;
    int b = 8;
    while (b < 11 && ((i64)1 << b) < n) b++;
    int passes = (nbits + b - 1) / b;
    b = (nbits + passes - 1) / passes; /* balance the digits */
    const i64 nb = (i64)1 << b;
    const u64 mask = (u64)nb - 1;
    i64 *count = calloc((size_t)(nb * passes), sizeof(i64));
    u64 *k2 = malloc((size_t)n * sizeof(u64));
    i64 *i2 = idx ? malloc((size_t)n * sizeof(i64)) : NULL;
    if (!count || !k2 || (idx && !i2)) {
        free(count);
        free(k2);
        free(i2);
        return -1;
    }
    for (i64 i = 0; i < n; i++) {
        u64 k = key[i];
        for (int p = 0; p < passes; p++) count[p * nb + ((k >> (p * b)) & mask)]++;
    }
    u64 *ks = key, *kd = k2;
    i64 *is = idx, *id = i2;
    for (int p = 0; p < passes; p++) {
        i64 *c = count + p * nb;
        const int shift = p * b;
        if (c[(ks[0] >> shift) & mask] == n) continue; /* one digit everywhere */
        i64 pos = 0;
        for (i64 d = 0; d < nb; d++) {
            i64 t = c[d];
            c[d] = pos;
            pos += t;
        }
        if (idx) {
            for (i64 i = 0; i < n; i++) {
                i64 q = c[(ks[i] >> shift) & mask]++;
                kd[q] = ks[i];
                id[q] = is[i];
            }
        } else {
            for (i64 i = 0; i < n; i++) kd[c[(ks[i] >> shift) & mask]++] = ks[i];
        }
        u64 *kt = ks;
        ks = kd;
        kd = kt;
        i64 *it = is;
        is = id;
        id = it;
    }
    if (ks != key) {
        memcpy(key, ks, (size_t)n * sizeof(u64));
        if (idx) memcpy(idx, is, (size_t)n * sizeof(i64));
    }
    free(count);
    free(k2);
    free(i2);
    return 0;
}

/* the k-th smallest of a[0..n) (0-based; reorders a): what np.partition(a, k)[k] is */
static double kth_smallest(double *a, i64 n, i64 k) {
    i64 lo = 0, hi = n - 1;
    while (lo < hi) {
        double x = a[lo], y = a[(lo + hi) / 2], z = a[hi]; /* median of three as pivot */
        double pivot = x < y ? (y < z ? y : (x < z ? z : x)) : (x < z ? x : (y < z ? z : y));
        i64 i = lo, j = hi;
        while (i <= j) {
            while (a[i] < pivot) i++;
            while (a[j] > pivot) j--;
            if (i <= j) {
                double t = a[i];
                a[i] = a[j];
                a[j] = t;
                i++;
                j--;
            }
        }
        if (k <= j) {
            hi = j;
        } else if (k >= i) {
            lo = i;
        } else {
            return a[k];
        }
    }
    return a[k];
}

/* ---------------------------------------------------------------- buffers */

/* the item is a float (kind 'f') or a signed integer (kind 'i') of itemsize bytes */
static int format_is(const Py_buffer *view, char kind) {
    const char *fmt = view->format ? view->format : "B";
    if (*fmt == '<' || *fmt == '=' || *fmt == '@') fmt++;
    if (fmt[0] == 0 || fmt[1] != 0) return 0;
    if (kind == 'f') return fmt[0] == 'd';
    return strchr("hilq", fmt[0]) != NULL;
}

static int get_buf(PyObject *obj, Py_buffer *view, Py_ssize_t itemsize, char kind,
                   const char *what) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    if (view->itemsize != itemsize || view->len % (3 * itemsize) != 0 || !format_is(view, kind)) {
        PyErr_Format(PyExc_TypeError,
                     "%s must be a C-contiguous (N, 3) buffer of %d-byte %s", what, (int)itemsize,
                     kind == 'f' ? "floats" : "integers");
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* ---------------------------------------------------------------- preprocess */

/* The reference preprocessing (bptdata.quantize.preprocess, docs/codec.md):
 * normalize, quantize, merge and sort vertices by (block, c, b, a), drop degenerate faces,
 * rotate each face smallest index first, stable-sort faces, optionally drop repeats, drop
 * unreferenced vertices. Fills *out_v (int16, 3 per vertex) and *out_f (int32, 3 per face).
 * Returns 0, 1 for input it does not take, -1 out of memory. */
static int preprocess(const double *v, i64 nv0, const i64 *f, i64 nf0, int bits, int sort_cell,
                      int drop_dup, double scale2, double eps, int16_t **out_v, i64 *out_nv,
                      int32_t **out_f, i64 *out_nf, i64 *collapsed) {
    int rc = -1;
    u64 *key = NULL, *fkey = NULL;
    i64 *order = NULL, *rank = NULL, *g = NULL, *forder = NULL, *newidx = NULL;
    u64 *ukey = NULL;
    const i64 n = (i64)1 << bits;
    const i64 cells = n / sort_cell;
    double lo[3], hi[3];
    for (int k = 0; k < 3; k++) lo[k] = hi[k] = v[k];
    for (i64 i = 0; i < nv0; i++) {
        for (int k = 0; k < 3; k++) {
            double x = v[3 * i + k];
            if (!isfinite(x)) return 1;
            if (x < lo[k]) lo[k] = x;
            if (x > hi[k]) hi[k] = x;
        }
    }
    for (i64 k = 0; k < 3 * nf0; k++)
        if (f[k] < 0 || f[k] >= nv0) return 1;
    double ctr[3], ext = hi[0] - lo[0];
    for (int k = 0; k < 3; k++) {
        ctr[k] = (lo[k] + hi[k]) / 2.0;
        double e = hi[k] - lo[k];
        if (e > ext) ext = e;
    }
    const double scale = scale2 / (ext + eps);
    const double nd = (double)n;
    u64 maxkey = 0;
    key = malloc((size_t)nv0 * sizeof(u64));
    order = malloc((size_t)nv0 * sizeof(i64));
    rank = malloc((size_t)nv0 * sizeof(i64));
    if (!key || !order || !rank) goto done;
    for (i64 i = 0; i < nv0; i++) {
        i64 q[3];
        for (int k = 0; k < 3; k++) {
            double t = v[3 * i + k] - ctr[k];
            t *= scale;
            t += 1.0;
            t /= 2.0;
            t *= nd;
            t -= 0.5;
            t = rint(t);
            if (t < 0) t = 0;
            if (t > (double)(n - 1)) t = (double)(n - 1);
            q[k] = (i64)t;
        }
        i64 a = q[2], b = q[0], c = q[1];
        i64 block = (c / sort_cell) * (cells * cells) + (b / sort_cell) * cells + a / sort_cell;
        key[i] = (u64)(((block * n + c) * n + b) * n + a);
        if (key[i] > maxkey) maxkey = key[i];
        order[i] = i;
    }
    if (radix_sort(key, order, nv0, maxkey) < 0) goto done;
    ukey = malloc((size_t)nv0 * sizeof(u64));
    if (!ukey) goto done;
    i64 nv = 0;
    for (i64 i = 0; i < nv0; i++) {
        if (i == 0 || key[i] != key[i - 1]) ukey[nv++] = key[i];
        rank[order[i]] = nv - 1;
    }
    /* faces: rank, drop degenerate, rotate smallest first */
    g = malloc((size_t)(3 * (nf0 > 0 ? nf0 : 1)) * sizeof(i64));
    if (!g) goto done;
    i64 nf = 0;
    for (i64 j = 0; j < nf0; j++) {
        i64 x = rank[f[3 * j]], y = rank[f[3 * j + 1]], z = rank[f[3 * j + 2]];
        if (x == y || y == z || x == z) continue;
        i64 *o = g + 3 * nf++;
        if (y < x && y < z) {
            o[0] = y, o[1] = z, o[2] = x;
        } else if (z < x && z < y) {
            o[0] = z, o[1] = x, o[2] = y;
        } else {
            o[0] = x, o[1] = y, o[2] = z;
        }
    }
    *collapsed = nf0 - nf;
    /* stable sort by (first, min(rest), max(rest)) */
    fkey = malloc((size_t)(nf > 0 ? nf : 1) * sizeof(u64));
    forder = malloc((size_t)(nf > 0 ? nf : 1) * sizeof(i64));
    if (!fkey || !forder) goto done;
    for (i64 j = 0; j < nf; j++) forder[j] = j;
    if (nv < ((i64)1 << 21)) {
        for (i64 j = 0; j < nf; j++) {
            i64 *o = g + 3 * j;
            i64 l = o[1] < o[2] ? o[1] : o[2], h = o[1] < o[2] ? o[2] : o[1];
            fkey[j] = (u64)((o[0] * nv + l) * nv + h);
        }
        if (radix_sort(fkey, forder, nf, (u64)nv * nv * nv) < 0) goto done;
    } else { /* lexsort: stable passes on the least significant part first */
        for (int part = 2; part >= 0; part--) {
            for (i64 j = 0; j < nf; j++) {
                i64 *o = g + 3 * forder[j];
                i64 l = o[1] < o[2] ? o[1] : o[2], h = o[1] < o[2] ? o[2] : o[1];
                fkey[j] = (u64)(part == 0 ? o[0] : part == 1 ? l : h);
            }
            if (radix_sort(fkey, forder, nf, (u64)nv) < 0) goto done;
        }
    }
    /* drop repeats (same sorted triple as the previous face), mark used vertices */
    newidx = calloc((size_t)(nv > 0 ? nv : 1), sizeof(i64));
    *out_f = malloc((size_t)(3 * (nf > 0 ? nf : 1)) * sizeof(int32_t));
    if (!newidx || !*out_f) goto done;
    i64 m = 0;
    i64 pl = -1, ph = -1, p0 = -1;
    for (i64 j = 0; j < nf; j++) {
        i64 *o = g + 3 * forder[j];
        i64 l = o[1] < o[2] ? o[1] : o[2], h = o[1] < o[2] ? o[2] : o[1];
        if (drop_dup && j > 0 && o[0] == p0 && l == pl && h == ph) continue;
        p0 = o[0], pl = l, ph = h;
        for (int k = 0; k < 3; k++) {
            newidx[o[k]] = 1;
            (*out_f)[3 * m + k] = (int32_t)o[k];
        }
        m++;
    }
    i64 used = 0;
    for (i64 i = 0; i < nv; i++) newidx[i] = newidx[i] ? used++ : -1;
    for (i64 k = 0; k < 3 * m; k++) (*out_f)[k] = (int32_t)newidx[(*out_f)[k]];
    *out_v = malloc((size_t)(3 * (used > 0 ? used : 1)) * sizeof(int16_t));
    if (!*out_v) goto done;
    for (i64 i = 0; i < nv; i++) {
        if (newidx[i] < 0) continue;
        i64 kk = (i64)ukey[i], o = 3 * newidx[i];
        (*out_v)[o] = (int16_t)((kk / n) % n);
        (*out_v)[o + 1] = (int16_t)((kk / (n * n)) % n);
        (*out_v)[o + 2] = (int16_t)(kk % n);
    }
    *out_nv = used;
    *out_nf = m;
    rc = 0;
done:
    free(key);
    free(order);
    free(rank);
    free(ukey);
    free(g);
    free(fkey);
    free(forder);
    free(newidx);
    return rc;
}

static PyObject *py_preprocess(PyObject *self, PyObject *args) {
    PyObject *vobj, *fobj;
    int bits, sort_cell, drop_dup;
    double scale2, eps;
    if (!PyArg_ParseTuple(args, "OOiipdd", &vobj, &fobj, &bits, &sort_cell, &drop_dup, &scale2,
                          &eps))
        return NULL;
    if (bits < 1 || bits > 10 || sort_cell < 1) Py_RETURN_NONE; /* keys fit 62 bits */
    Py_buffer vb, fb;
    if (get_buf(vobj, &vb, 8, 'f', "vertices") < 0) return NULL;
    if (get_buf(fobj, &fb, 8, 'i', "faces") < 0) {
        PyBuffer_Release(&vb);
        return NULL;
    }
    i64 nv0 = vb.len / 24, nf0 = fb.len / 24;
    int16_t *ov = NULL;
    int32_t *of = NULL;
    i64 onv = 0, onf = 0, collapsed = 0;
    int rc = 1;
    if (nv0 > 0 && nf0 > 0 && nv0 < ((i64)1 << 31) && nf0 < ((i64)1 << 31)) {
        Py_BEGIN_ALLOW_THREADS
        rc = preprocess((const double *)vb.buf, nv0, (const i64 *)fb.buf, nf0, bits, sort_cell,
                        drop_dup, scale2, eps, &ov, &onv, &of, &onf, &collapsed);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&vb);
    PyBuffer_Release(&fb);
    PyObject *result = NULL;
    if (rc < 0) {
        PyErr_NoMemory();
    } else if (rc > 0) {
        result = Py_None;
        Py_INCREF(result);
    } else {
        PyObject *pv = PyByteArray_FromStringAndSize((const char *)ov, 6 * onv);
        PyObject *pf = PyByteArray_FromStringAndSize((const char *)of, 12 * onf);
        if (pv && pf) result = Py_BuildValue("(OOL)", pv, pf, (long long)collapsed);
        Py_XDECREF(pv);
        Py_XDECREF(pf);
    }
    free(ov);
    free(of);
    return result;
}

/* ---------------------------------------------------------------- metrics */

typedef struct {
    i64 num_edges, boundary, nonmanifold, components;
    double edge_cv, vmean, vstd, v6, flat_share, lattice;
} Metrics;

static i64 find(i64 *p, i64 x) {
    while (p[x] != x) {
        p[x] = p[p[x]];
        x = p[x];
    }
    return x;
}

/* lattice_share of bptdata.metrics over raw vertices (V0, 3); returns 0, 1 (not taken), -1 */
static int lattice(const double *v, i64 n, int min_levels, double tol, double *out) {
    if (n == 0) {
        *out = NAN;
        return 0;
    }
    double lo[3], hi[3];
    for (int k = 0; k < 3; k++) lo[k] = hi[k] = v[k];
    for (i64 i = 0; i < n; i++)
        for (int k = 0; k < 3; k++) {
            double x = v[3 * i + k];
            if (!isfinite(x)) return 1;
            if (x < lo[k]) lo[k] = x;
            if (x > hi[k]) hi[k] = x;
        }
    double extent = hi[0] - lo[0];
    for (int k = 1; k < 3; k++)
        if (hi[k] - lo[k] > extent) extent = hi[k] - lo[k];
    if (!(extent > 0)) {
        *out = 0.0;
        return 0;
    }
    int rc = -1;
    /* np.round(u, 9) = rint(u * 1e9) / 1e9: the integers K = rint(u * 1e9) <= 1e9 order and
     * compare exactly like the rounded values (K -> K / 1e9 is strictly increasing there) */
    double *r = malloc((size_t)(3 * n) * sizeof(double));
    u64 *col = malloc((size_t)n * sizeof(u64));
    double *lev = malloc((size_t)n * sizeof(double));
    unsigned char *on = calloc((size_t)n, 1);
    if (!r || !col || !lev || !on) goto done;
    for (i64 i = 0; i < 3 * n; i++) {
        double u = (v[i] - lo[i % 3]) / extent;
        r[i] = rint(u * 1e9);
    }
    int any = 0;
    for (int k = 0; k < 3; k++) {
        for (i64 i = 0; i < n; i++) col[i] = (u64)r[3 * i + k];
        if (radix_sort(col, NULL, n, 1000000000u) < 0) goto done;
        /* the values at least three vertices share: a run start equal to the value 2 on */
        i64 nl = 0;
        for (i64 i = 0; i + 2 < n; i++)
            if ((i == 0 || col[i] != col[i - 1]) && col[i + 2] == col[i])
                lev[nl++] = (double)col[i] / 1e9;
        if (nl < min_levels || nl < 2) continue;
        double origin = lev[0]; /* the grid's origin: the smallest shared value */
        for (i64 i = 0; i + 1 < nl; i++) lev[i] = lev[i + 1] - lev[i]; /* gaps, in place */
        double h = kth_smallest(lev, nl - 1, (nl - 1) / 2);            /* their median */
        if (!(h > 0)) continue;
        any = 1;
        for (i64 i = 0; i < n; i++) {
            double t = (r[3 * i + k] / 1e9 - origin) / h;
            if (fabs(t - rint(t)) < tol) on[i]++;
        }
    }
    if (!any) {
        *out = 0.0;
    } else {
        i64 c = 0;
        for (i64 i = 0; i < n; i++) c += on[i] >= 2;
        *out = (double)c / (double)n;
    }
    rc = 0;
done:
    free(r);
    free(col);
    free(lev);
    free(on);
    return rc;
}

/* returns 0, 1 (not taken), -1 (out of memory) */
static int metrics(const int16_t *qv, i64 nv, const int32_t *f, i64 nf, double flat_keep,
                   Metrics *out) {
    int rc = -1;
    i64 ne = 3 * nf;
    u64 *key = malloc((size_t)ne * sizeof(u64));
    i64 *ea = malloc((size_t)ne * sizeof(i64)), *eb = malloc((size_t)ne * sizeof(i64));
    i64 *cnt = malloc((size_t)ne * sizeof(i64));
    i64 *val = calloc((size_t)nv, sizeof(i64)), *par = malloc((size_t)nv * sizeof(i64));
    i64 *corners = calloc((size_t)nv, sizeof(i64));
    unsigned char *bnd = calloc((size_t)nv, 1);
    double *len = malloc((size_t)ne * sizeof(double)), *tmp = NULL;
    double *nrm = malloc((size_t)(3 * nf) * sizeof(double));
    double *s = calloc((size_t)(3 * nv), sizeof(double));
    if (!key || !ea || !eb || !cnt || !val || !par || !corners || !bnd || !len || !nrm || !s)
        goto done;
    for (i64 k = 0; k < 3 * nf; k++)
        if (f[k] < 0 || f[k] >= nv) {
            rc = 1;
            goto done;
        }
    /* unique undirected edges in (min, max) order, with how many faces share each */
    for (i64 j = 0; j < nf; j++)
        for (int c = 0; c < 3; c++) {
            i64 a = f[3 * j + c], b = f[3 * j + (c + 1) % 3];
            key[3 * j + c] = (u64)((a < b ? a : b) * nv + (a < b ? b : a));
        }
    if (radix_sort(key, NULL, ne, (u64)nv * (u64)nv) < 0) goto done;
    i64 E = 0;
    for (i64 i = 0; i < ne; i++) {
        if (i == 0 || key[i] != key[i - 1]) {
            ea[E] = (i64)(key[i] / (u64)nv);
            eb[E] = (i64)(key[i] % (u64)nv);
            cnt[E++] = 0;
        }
        cnt[E - 1]++;
    }
    out->num_edges = E;
    out->boundary = out->nonmanifold = 0;
    for (i64 e = 0; e < E; e++) {
        out->boundary += cnt[e] == 1;
        out->nonmanifold += cnt[e] > 2;
        if (cnt[e] == 1) bnd[ea[e]] = bnd[eb[e]] = 1;
        val[ea[e]]++;
        val[eb[e]]++;
    }
    /* connected components (union-find; the count is what numpy's version finds too) */
    for (i64 i = 0; i < nv; i++) par[i] = i;
    i64 comps = nv;
    for (i64 e = 0; e < E; e++) {
        i64 x = find(par, ea[e]), y = find(par, eb[e]);
        if (x != y) {
            par[x > y ? x : y] = x < y ? x : y;
            comps--;
        }
    }
    out->components = comps;
    /* edge-length coefficient of variation */
    tmp = malloc((size_t)(E > nv ? E : nv) * sizeof(double));
    if (!tmp) goto done;
    for (i64 e = 0; e < E; e++) {
        double d2 = 0.0;
        for (int k = 0; k < 3; k++) {
            double d = (double)qv[3 * ea[e] + k] - (double)qv[3 * eb[e] + k];
            d2 = k ? d2 + d * d : d * d;
        }
        len[e] = sqrt(d2);
    }
    if (E == 0) {
        out->edge_cv = NAN;
    } else {
        double mean = np_sum(len, E) / (double)E;
        out->edge_cv = mean > 0 ? np_std(len, E, mean, tmp) / mean : NAN;
    }
    /* valence mean, std, share of 6 */
    i64 vsum = 0, six = 0;
    for (i64 i = 0; i < nv; i++) {
        vsum += val[i];
        six += val[i] == 6;
        tmp[i] = (double)val[i];
    }
    out->vmean = (double)vsum / (double)nv;
    {
        double *t2 = malloc((size_t)nv * sizeof(double));
        if (!t2) goto done;
        out->vstd = np_std(tmp, nv, out->vmean, t2);
        free(t2);
    }
    out->v6 = (double)six / (double)nv;
    /* flat vertex share: unit face normals summed per vertex, in face order */
    for (i64 j = 0; j < nf; j++) {
        const int16_t *a = qv + 3 * f[3 * j], *b = qv + 3 * f[3 * j + 1], *c = qv + 3 * f[3 * j + 2];
        double u[3], w[3], *n = nrm + 3 * j;
        for (int k = 0; k < 3; k++) {
            u[k] = (double)b[k] - (double)a[k];
            w[k] = (double)c[k] - (double)a[k];
        }
        n[0] = u[1] * w[2] - u[2] * w[1];
        n[1] = u[2] * w[0] - u[0] * w[2];
        n[2] = u[0] * w[1] - u[1] * w[0];
        double norm = sqrt((n[0] * n[0] + n[1] * n[1]) + n[2] * n[2]);
        for (int k = 0; k < 3; k++) n[k] = norm > 0 ? n[k] / norm : 0.0;
        for (int c2 = 0; c2 < 3; c2++) {
            i64 x = f[3 * j + c2];
            corners[x]++;
            for (int k = 0; k < 3; k++) s[3 * x + k] += n[k];
        }
    }
    i64 interior = 0, flat = 0;
    for (i64 i = 0; i < nv; i++) {
        if (bnd[i] || corners[i] < 3) continue;
        interior++;
        double *t = s + 3 * i;
        double mag = sqrt((t[0] * t[0] + t[1] * t[1]) + t[2] * t[2]);
        flat += mag >= (double)corners[i] * flat_keep;
    }
    out->flat_share = interior ? (double)flat / (double)interior : 0.0;
    rc = 0;
done:
    free(key);
    free(ea);
    free(eb);
    free(cnt);
    free(val);
    free(par);
    free(corners);
    free(bnd);
    free(len);
    free(tmp);
    free(nrm);
    free(s);
    return rc;
}

static PyObject *py_metrics(PyObject *self, PyObject *args) {
    PyObject *vobj, *fobj, *robj;
    double flat_keep, lattice_tol;
    int min_levels;
    if (!PyArg_ParseTuple(args, "OOOddi", &vobj, &fobj, &robj, &flat_keep, &lattice_tol,
                          &min_levels))
        return NULL;
    Py_buffer vb, fb, rb;
    if (get_buf(vobj, &vb, 2, 'i', "vertices") < 0) return NULL;
    if (get_buf(fobj, &fb, 4, 'i', "faces") < 0) {
        PyBuffer_Release(&vb);
        return NULL;
    }
    if (get_buf(robj, &rb, 8, 'f', "raw_vertices") < 0) {
        PyBuffer_Release(&vb);
        PyBuffer_Release(&fb);
        return NULL;
    }
    i64 nv = vb.len / 6, nf = fb.len / 12, nr = rb.len / 24;
    Metrics m = {0};
    int rc = 1;
    if (nv > 0 && nf > 0 && nv < ((i64)1 << 31) && nf < ((i64)1 << 31)) {
        Py_BEGIN_ALLOW_THREADS
        rc = metrics((const int16_t *)vb.buf, nv, (const int32_t *)fb.buf, nf, flat_keep, &m);
        if (rc == 0) rc = lattice((const double *)rb.buf, nr, min_levels, lattice_tol, &m.lattice);
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&vb);
    PyBuffer_Release(&fb);
    PyBuffer_Release(&rb);
    if (rc < 0) return PyErr_NoMemory();
    if (rc > 0) Py_RETURN_NONE;
    return Py_BuildValue("{sLsLsLsLsdsdsdsdsdsd}", "num_edges", (long long)m.num_edges,
                         "boundary_edges", (long long)m.boundary, "nonmanifold_edges",
                         (long long)m.nonmanifold, "components", (long long)m.components,
                         "edge_length_cv", m.edge_cv, "valence_mean", m.vmean, "valence_std",
                         m.vstd, "valence6_share", m.v6, "flat_vertex_share", m.flat_share,
                         "lattice_share", m.lattice);
}

/* ---------------------------------------------------------------- closest point */

static inline double dot3(const double *x, const double *y) {
    return (x[0] * y[0] + x[1] * y[1]) + x[2] * y[2];
}

static inline double dist3(const double *p, const double *q) {
    double d0 = p[0] - q[0], d1 = p[1] - q[1], d2 = p[2] - q[2];
    return sqrt((d0 * d0 + d1 * d1) + d2 * d2);
}

/* bptdata.metrics.closest_point_distance for point p and triangle (a, b, c): Ericson's
 * region test, the regions tried in the reference's order, the same operations */
static double closest_distance(const double *p, const double *a, const double *b, const double *c) {
    double ab[3], ac[3], ap[3], bp[3], cp[3], bc[3], res[3];
    for (int k = 0; k < 3; k++) {
        ab[k] = b[k] - a[k];
        ac[k] = c[k] - a[k];
        ap[k] = p[k] - a[k];
        bp[k] = p[k] - b[k];
        cp[k] = p[k] - c[k];
        bc[k] = c[k] - b[k];
    }
    double d1 = dot3(ab, ap), d2 = dot3(ac, ap), d3 = dot3(ab, bp), d4 = dot3(ac, bp);
    double d5 = dot3(ab, cp), d6 = dot3(ac, cp);
    double va = d3 * d6 - d5 * d4, vb = d5 * d2 - d1 * d6, vc = d1 * d4 - d3 * d2;
    double denom = va + vb + vc;
    if (d1 <= 0 && d2 <= 0) {
        for (int k = 0; k < 3; k++) res[k] = a[k];
    } else if (d3 >= 0 && d4 <= d3) {
        for (int k = 0; k < 3; k++) res[k] = b[k];
    } else if (d6 >= 0 && d5 <= d6) {
        for (int k = 0; k < 3; k++) res[k] = c[k];
    } else if (vc <= 0 && d1 >= 0 && d3 <= 0) {
        double t = d1 / (d1 - d3);
        for (int k = 0; k < 3; k++) res[k] = a[k] + ab[k] * t;
    } else if (vb <= 0 && d2 >= 0 && d6 <= 0) {
        double t = d2 / (d2 - d6);
        for (int k = 0; k < 3; k++) res[k] = a[k] + ac[k] * t;
    } else if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0) {
        double t = (d4 - d3) / ((d4 - d3) + (d5 - d6));
        for (int k = 0; k < 3; k++) res[k] = b[k] + bc[k] * t;
    } else {
        double v = vb / denom, w = vc / denom;
        for (int k = 0; k < 3; k++) res[k] = a[k] + ab[k] * v + ac[k] * w;
    }
    if (!(isfinite(res[0]) && isfinite(res[1]) && isfinite(res[2]))) { /* zero area */
        double da = dist3(p, a), db = dist3(p, b), dc = dist3(p, c);
        const double *best = a;
        double m = da;
        if (db < m) best = b, m = db;
        if (dc < m) best = c;
        for (int k = 0; k < 3; k++) res[k] = best[k];
    }
    return dist3(p, res);
}

static PyObject *py_closest_distances(PyObject *self, PyObject *args) {
    PyObject *pobj, *tobj, *iobj;
    if (!PyArg_ParseTuple(args, "OOO", &pobj, &tobj, &iobj)) return NULL;
    Py_buffer pb, tb, ib;
    if (get_buf(pobj, &pb, 8, 'f', "points") < 0) return NULL;
    if (PyObject_GetBuffer(tobj, &tb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyBuffer_Release(&pb);
        return NULL;
    }
    if (PyObject_GetBuffer(iobj, &ib, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyBuffer_Release(&pb);
        PyBuffer_Release(&tb);
        return NULL;
    }
    PyObject *result = NULL;
    i64 np_ = pb.len / 24, nt = tb.len / 72, ni = ib.len / 8;
    if (tb.itemsize != 8 || tb.len % 72 != 0 || ib.itemsize != 8 || np_ == 0 || ni % np_ != 0 ||
        !format_is(&tb, 'f') || !format_is(&ib, 'i')) {
        PyErr_SetString(PyExc_TypeError,
                        "points (N, 3) float64, triangles (T, 3, 3) float64, index (N, k) int64");
        goto done;
    }
    const double *p = pb.buf, *t = tb.buf;
    const i64 *idx = ib.buf;
    i64 k = ni / np_;
    for (i64 j = 0; j < ni; j++)
        if (idx[j] < 0 || idx[j] >= nt) {
            PyErr_SetString(PyExc_IndexError, "triangle index out of range");
            goto done;
        }
    result = PyByteArray_FromStringAndSize(NULL, (Py_ssize_t)(8 * ni));
    if (!result) goto done;
    double *out = (double *)PyByteArray_AS_STRING(result);
    Py_BEGIN_ALLOW_THREADS
    for (i64 j = 0; j < ni; j++) {
        const double *tri = t + 9 * idx[j];
        out[j] = closest_distance(p + 3 * (j / k), tri, tri + 3, tri + 6);
    }
    Py_END_ALLOW_THREADS
done:
    PyBuffer_Release(&pb);
    PyBuffer_Release(&tb);
    PyBuffer_Release(&ib);
    return result;
}

/* ---------------------------------------------------------------- glTF header index */

/* The parts of a glTF JSON document that bptdata.io.precheck._gltf_faces reads (accessor counts,
 * mesh primitives' indices and POSITION, node meshes and children, scene nodes), without
 * building the rest: json.loads makes a Python object of every number and string of the
 * header, which costs more than the count itself on small files. The whole text is checked
 * against the JSON grammar. Anything the Python path would read differently is declined
 * (None, and the caller runs json.loads): non-ASCII or control bytes in strings, NaN and
 * Infinity, escapes in the keys of the objects read, a read key given twice, a read field of
 * another type than an integer (or null for indices, POSITION and mesh), integers of more
 * than 18 digits, nesting deeper than 200. */

typedef struct {
    const unsigned char *p, *end;
    int depth;
} Json;

static void j_ws(Json *j) {
    while (j->p < j->end && (*j->p == ' ' || *j->p == '\t' || *j->p == '\n' || *j->p == '\r'))
        j->p++;
}

static int j_hex(unsigned char c) {
    return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'f') || (c >= 'A' && c <= 'F');
}

/* a string at '"': its body (without quotes) in s, n; esc set when it holds an escape */
static int j_string(Json *j, const unsigned char **s, Py_ssize_t *n, int *esc) {
    if (j->p >= j->end || *j->p != '"') return 0;
    const unsigned char *start = ++j->p;
    *esc = 0;
    while (j->p < j->end) {
        unsigned char c = *j->p;
        if (c == '"') {
            *s = start;
            *n = j->p - start;
            j->p++;
            return 1;
        }
        if (c < 0x20 || c >= 0x80) return 0;
        if (c == '\\') {
            *esc = 1;
            if (++j->p >= j->end) return 0;
            c = *j->p;
            if (c == 'u') {
                for (int k = 0; k < 4; k++)
                    if (++j->p >= j->end || !j_hex(*j->p)) return 0;
            } else if (!(c == '"' || c == '\\' || c == '/' || c == 'b' || c == 'f' || c == 'n' ||
                         c == 'r' || c == 't')) {
                return 0;
            }
        }
        j->p++;
    }
    return 0;
}

/* a number; *kind 1: an integer (value in *v), 2: an integer of more than 18 digits, 0: not */
static int j_number(Json *j, int *kind, i64 *v) {
    const unsigned char *p = j->p, *e = j->end;
    int neg = 0, digits = 0;
    i64 val = 0;
    if (p < e && *p == '-') neg = 1, p++;
    if (p >= e) return 0;
    if (*p == '0') {
        p++, digits = 1;
    } else if (*p >= '1' && *p <= '9') {
        while (p < e && *p >= '0' && *p <= '9') {
            if (digits < 18) val = 10 * val + (*p - '0');
            digits++, p++;
        }
    } else {
        return 0;
    }
    *kind = digits > 18 ? 2 : 1;
    if (p < e && *p == '.') {
        if (++p >= e || !(*p >= '0' && *p <= '9')) return 0;
        while (p < e && *p >= '0' && *p <= '9') p++;
        *kind = 0;
    }
    if (p < e && (*p == 'e' || *p == 'E')) {
        p++;
        if (p < e && (*p == '+' || *p == '-')) p++;
        if (p >= e || !(*p >= '0' && *p <= '9')) return 0;
        while (p < e && *p >= '0' && *p <= '9') p++;
        *kind = 0;
    }
    *v = neg ? -val : val;
    j->p = p;
    return 1;
}

static int j_literal(Json *j, const char *lit) {
    size_t n = strlen(lit);
    if ((size_t)(j->end - j->p) < n || memcmp(j->p, lit, n) != 0) return 0;
    j->p += n;
    return 1;
}

/* at an opening bracket: 1 when a member follows, 2 when the container is empty (and passed),
 * 0 when nested too deep */
static int j_enter(Json *j, unsigned char close) {
    if (++j->depth > 200) return 0;
    j->p++;
    j_ws(j);
    if (j->p < j->end && *j->p == close) {
        j->p++, j->depth--;
        return 2;
    }
    return 1;
}

/* after a member: 1 at ',' (another follows), 2 at close (the container ends), 0 otherwise */
static int j_after(Json *j, unsigned char close) {
    j_ws(j);
    if (j->p >= j->end) return 0;
    if (*j->p == ',') {
        j->p++;
        return 1;
    }
    if (*j->p != close) return 0;
    j->p++, j->depth--;
    return 2;
}

/* any value, checked and passed over */
static int j_skip(Json *j) {
    j_ws(j);
    if (j->p >= j->end) return 0;
    unsigned char c = *j->p;
    if (c == '"') {
        const unsigned char *s;
        Py_ssize_t n;
        int esc;
        return j_string(j, &s, &n, &esc);
    }
    if (c == '{' || c == '[') {
        unsigned char close = c == '{' ? '}' : ']';
        int state = j_enter(j, close);
        while (state == 1) {
            if (c == '{') {
                const unsigned char *s;
                Py_ssize_t n;
                int esc;
                j_ws(j);
                if (!j_string(j, &s, &n, &esc)) return 0;
                j_ws(j);
                if (j->p >= j->end || *j->p != ':') return 0;
                j->p++;
            }
            if (!j_skip(j)) return 0;
            state = j_after(j, close);
        }
        return state == 2;
    }
    if (c == 't') return j_literal(j, "true");
    if (c == 'f') return j_literal(j, "false");
    if (c == 'n') return j_literal(j, "null");
    int kind;
    i64 v;
    return j_number(j, &kind, &v);
}

/* the reader of one key's value inside an object: returns 1 (read), 0 (declined, or bad JSON),
 * -1 (a Python error is set) */
typedef int (*j_field)(Json *j, const unsigned char *key, Py_ssize_t n, PyObject *out);

static int key_is(const unsigned char *key, Py_ssize_t n, const char *name) {
    return (Py_ssize_t)strlen(name) == n && memcmp(key, name, n) == 0;
}

/* an object at '{', each key given to field (which passes over keys it does not read); a key
 * read twice is declined (json.loads keeps the last, the readers here the first) */
static int j_object(Json *j, j_field field, PyObject *out) {
    j_ws(j);
    if (j->p >= j->end || *j->p != '{') return 0;
    int state = j_enter(j, '}');
    while (state == 1) {
        const unsigned char *key;
        Py_ssize_t n;
        int esc, r;
        j_ws(j);
        if (!j_string(j, &key, &n, &esc) || esc) return 0;
        j_ws(j);
        if (j->p >= j->end || *j->p != ':') return 0;
        j->p++;
        j_ws(j);
        r = field(j, key, n, out);
        if (r <= 0) return r;
        state = j_after(j, '}');
    }
    return state == 2;
}

/* an integer (or null, where allow_null) into out[name]; a key given twice is declined */
static int j_int_into(Json *j, PyObject *out, const char *name, int allow_null) {
    if (PyDict_GetItemString(out, name) != NULL) return 0;
    PyObject *val;
    if (allow_null && j->p < j->end && *j->p == 'n') {
        if (!j_literal(j, "null")) return 0;
        val = Py_NewRef(Py_None);
    } else {
        int kind;
        i64 v;
        if (j->p >= j->end || !(*j->p == '-' || (*j->p >= '0' && *j->p <= '9'))) return 0;
        if (!j_number(j, &kind, &v) || kind != 1) return 0;
        val = PyLong_FromLongLong(v);
        if (!val) return -1;
    }
    int r = PyDict_SetItemString(out, name, val);
    Py_DECREF(val);
    return r < 0 ? -1 : 1;
}

/* an array at '[' of elements read by element(j, list) */
typedef int (*j_element)(Json *j, PyObject *list);

static int j_array_into(Json *j, PyObject *out, const char *name, j_element element) {
    if (PyDict_GetItemString(out, name) != NULL) return 0;
    if (j->p >= j->end || *j->p != '[') return 0;
    PyObject *list = PyList_New(0);
    if (!list) return -1;
    int r = PyDict_SetItemString(out, name, list);
    Py_DECREF(list);
    if (r < 0) return -1;
    int state = j_enter(j, ']');
    while (state == 1) {
        j_ws(j);
        r = element(j, list);
        if (r <= 0) return r;
        state = j_after(j, ']');
    }
    return state == 2;
}

static int el_int(Json *j, PyObject *list) {
    int kind;
    i64 v;
    if (j->p >= j->end || !(*j->p == '-' || (*j->p >= '0' && *j->p <= '9'))) return 0;
    if (!j_number(j, &kind, &v) || kind != 1) return 0;
    PyObject *val = PyLong_FromLongLong(v);
    if (!val) return -1;
    int r = PyList_Append(list, val);
    Py_DECREF(val);
    return r < 0 ? -1 : 1;
}

/* an object element read by field, appended as a dict */
static int el_object(Json *j, PyObject *list, j_field field) {
    PyObject *d = PyDict_New();
    if (!d) return -1;
    int r = PyList_Append(list, d);
    Py_DECREF(d);
    if (r < 0) return -1;
    return j_object(j, field, d);
}

static int f_accessor(Json *j, const unsigned char *k, Py_ssize_t n, PyObject *out) {
    if (key_is(k, n, "count")) return j_int_into(j, out, "count", 0);
    return j_skip(j);
}
static int f_attributes(Json *j, const unsigned char *k, Py_ssize_t n, PyObject *out) {
    if (key_is(k, n, "POSITION")) return j_int_into(j, out, "POSITION", 1);
    return j_skip(j);
}
static int f_primitive(Json *j, const unsigned char *k, Py_ssize_t n, PyObject *out) {
    if (key_is(k, n, "indices")) return j_int_into(j, out, "indices", 1);
    if (key_is(k, n, "attributes")) {
        if (PyDict_GetItemString(out, "attributes") != NULL) return 0;
        PyObject *d = PyDict_New();
        if (!d) return -1;
        int r = PyDict_SetItemString(out, "attributes", d);
        Py_DECREF(d);
        return r < 0 ? -1 : j_object(j, f_attributes, d);
    }
    return j_skip(j);
}
static int el_primitive(Json *j, PyObject *list) { return el_object(j, list, f_primitive); }
static int f_mesh(Json *j, const unsigned char *k, Py_ssize_t n, PyObject *out) {
    if (key_is(k, n, "primitives")) return j_array_into(j, out, "primitives", el_primitive);
    return j_skip(j);
}
static int f_node(Json *j, const unsigned char *k, Py_ssize_t n, PyObject *out) {
    if (key_is(k, n, "mesh")) return j_int_into(j, out, "mesh", 1);
    if (key_is(k, n, "children")) return j_array_into(j, out, "children", el_int);
    return j_skip(j);
}
static int f_scene(Json *j, const unsigned char *k, Py_ssize_t n, PyObject *out) {
    if (key_is(k, n, "nodes")) return j_array_into(j, out, "nodes", el_int);
    return j_skip(j);
}
static int el_accessor(Json *j, PyObject *list) { return el_object(j, list, f_accessor); }
static int el_mesh(Json *j, PyObject *list) { return el_object(j, list, f_mesh); }
static int el_node(Json *j, PyObject *list) { return el_object(j, list, f_node); }
static int el_scene(Json *j, PyObject *list) { return el_object(j, list, f_scene); }

static int f_top(Json *j, const unsigned char *k, Py_ssize_t n, PyObject *out) {
    if (key_is(k, n, "accessors")) return j_array_into(j, out, "accessors", el_accessor);
    if (key_is(k, n, "meshes")) return j_array_into(j, out, "meshes", el_mesh);
    if (key_is(k, n, "nodes")) return j_array_into(j, out, "nodes", el_node);
    if (key_is(k, n, "scenes")) return j_array_into(j, out, "scenes", el_scene);
    return j_skip(j);
}

static PyObject *py_gltf_index(PyObject *self, PyObject *arg) {
    Py_buffer b;
    if (PyObject_GetBuffer(arg, &b, PyBUF_SIMPLE) < 0) return NULL;
    Json j = {(const unsigned char *)b.buf, (const unsigned char *)b.buf + b.len, 0};
    PyObject *doc = PyDict_New();
    int r = doc ? 1 : -1;
    if (r > 0) {
        r = j_object(&j, f_top, doc);
        if (r > 0) {
            j_ws(&j);
            if (j.p != j.end) r = 0;  /* anything after the document */
        }
    }
    PyBuffer_Release(&b);
    if (r > 0) return doc;
    Py_XDECREF(doc);
    if (r < 0) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"preprocess", py_preprocess, METH_VARARGS,
     "preprocess(vertices, faces, bits, sort_cell, drop_duplicate_faces, scale2, eps)\n"
     "-> (int16 vertex bytes, int32 face bytes, collapsed) or None (input not taken);\n"
     "vertices (V, 3) float64 and faces (F, 3) int64, C-contiguous."},
    {"metrics", py_metrics, METH_VARARGS,
     "metrics(vertices, faces, raw_vertices, 1 - flat_tol, lattice_tol, min_levels)\n"
     "-> dict of the core measures or None (input not taken); vertices (V, 3) int16, faces\n"
     "(F, 3) int32, raw_vertices (V0, 3) float64, C-contiguous."},
    {"gltf_index", py_gltf_index, METH_O,
     "gltf_index(json_bytes) -> a dict of the parts of a glTF document that\n"
     "bptdata.io.precheck._gltf_faces reads, or None (declined: use json.loads)."},
    {"closest_distances", py_closest_distances, METH_VARARGS,
     "closest_distances(points, triangles, index) -> float64 bytes (N * k): the distance of\n"
     "points[i] to triangles[index[i, j]]; points (N, 3), triangles (T, 3, 3) float64,\n"
     "index (N, k) int64, C-contiguous."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_mesh",
    "C fast paths of bptdata.quantize.preprocess and bptdata.metrics (same results as numpy).",
    -1, methods,
};

PyMODINIT_FUNC PyInit__mesh(void) { return PyModule_Create(&module); }
