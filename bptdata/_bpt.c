/* Fast path of bptdata.codec: BPT patch aggregation and token emission in C.
 *
 * Same algorithm and output as the pure-Python reference (codec.patches / codec.encode,
 * docs/codec.md, "The token stream"), in amortized O(F log d) for F faces of degree up to d:
 *
 * - vertex -> faces lists in CSR form, in face order;
 * - the first time a vertex becomes a patch centre, its unvisited faces become sorted
 *   (u, v, face) pairs, kept for its later patches; each rim vertex of that fan gets an entry
 *   with its count of unvisited pairs and the list of its pairs in sorted order;
 * - visiting a face updates the entries of its (already built) corners in O(1), so "first
 *   unvisited pair containing r" and "the smallest rim vertex in exactly one pair" (a lazy
 *   min-heap) never rescan a fan, however many times its centre opens a patch.
 *
 * Fans are allocated as they are built (bump allocation), so memory touched follows the
 * number of centres, not the worst case. No numpy C API: arrays come in through the buffer
 * protocol, tokens go out as a bytearray.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef int32_t i32;

/* every index below, up to 6 per face, must fit an int32 */
#define MAX_FACES 300000000

typedef struct {
    i32 u, v, f;
} Pair;

/* a pair of a built fan: rim vertices u < v, face f, their rim entries, end of its (u, v) run */
typedef struct {
    i32 u, v, f, eu, ev, runend;
} Slot;

/* a rim vertex of a built fan: unvisited pairs containing it, its occurrences [head, end) */
typedef struct {
    i32 vert, cnt, head, end;
} Rim;

typedef struct {
    i32 nf, nv;
    const i32 *faces; /* (nf, 3) */
    i32 *counts;      /* (nv,) unvisited faces per vertex */
    i32 *start;       /* (nv + 1,) CSR offsets into inc */
    i32 *inc;         /* (3nf,) faces of each vertex, in face order */
    char *visited;    /* (nf,) */
    /* per vertex, once built (slot_base >= 0): its slots, rim entries and heap */
    i32 *slot_base, *phead, *rim_base, *hsz;
    i32 *slot_of; /* (3nf,) slot of face f in the fan of its corner j, at 3f + j */
    Slot *slots;  /* bump-allocated, 3nf at most */
    Rim *rims;    /* bump-allocated, 6nf at most */
    i32 *occ;     /* slots by (rim vertex, sorted position), bump-allocated, 6nf at most */
    i32 *heap;    /* rim entries with count 1, min-heap on vert; parallel to rims */
    i32 slot_top, rim_top, occ_top;
    Pair *scratch_pairs;
    int64_t *scratch_keys;
} State;

static inline int pair_less(const Pair *x, const Pair *y) {
    if (x->u != y->u) return x->u < y->u;
    if (x->v != y->v) return x->v < y->v;
    return x->f < y->f;
}

static int pair_cmp(const void *a, const void *b) {
    const Pair *x = a, *y = b;
    return pair_less(x, y) ? -1 : (pair_less(y, x) ? 1 : 0);
}

static int key_cmp(const void *a, const void *b) {
    int64_t x = *(const int64_t *)a, y = *(const int64_t *)b;
    return (x > y) - (x < y);
}

static void sort_pairs(Pair *p, i32 n) {
    if (n > 48) {
        qsort(p, (size_t)n, sizeof(Pair), pair_cmp);
        return;
    }
    for (i32 i = 1; i < n; i++) {
        Pair t = p[i];
        i32 j = i - 1;
        while (j >= 0 && pair_less(&t, &p[j])) {
            p[j + 1] = p[j];
            j--;
        }
        p[j + 1] = t;
    }
}

static void sort_keys(int64_t *k, i32 n) {
    if (n > 48) {
        qsort(k, (size_t)n, sizeof(int64_t), key_cmp);
        return;
    }
    for (i32 i = 1; i < n; i++) {
        int64_t t = k[i];
        i32 j = i - 1;
        while (j >= 0 && k[j] > t) {
            k[j + 1] = k[j];
            j--;
        }
        k[j + 1] = t;
    }
}

/* ---------------------------------------------------------------- per-centre heap */

static void heap_push(State *s, i32 x, i32 e) {
    i32 *h = s->heap + s->rim_base[x];
    const Rim *R = s->rims;
    i32 i = s->hsz[x]++;
    h[i] = e;
    while (i > 0) {
        i32 p = (i - 1) / 2;
        if (R[h[p]].vert <= R[h[i]].vert) break;
        i32 t = h[p];
        h[p] = h[i];
        h[i] = t;
        i = p;
    }
}

static void heap_pop(State *s, i32 x) {
    i32 *h = s->heap + s->rim_base[x];
    const Rim *R = s->rims;
    i32 n = --s->hsz[x];
    h[0] = h[n];
    i32 i = 0;
    for (;;) {
        i32 l = 2 * i + 1, r = l + 1, m = i;
        if (l < n && R[h[l]].vert < R[h[m]].vert) m = l;
        if (r < n && R[h[r]].vert < R[h[m]].vert) m = r;
        if (m == i) break;
        i32 t = h[m];
        h[m] = h[i];
        h[i] = t;
        i = m;
    }
}

/* smallest rim vertex of x's fan in exactly one unvisited pair, as an entry; -1 if none */
static i32 heap_min(State *s, i32 x) {
    i32 *h = s->heap + s->rim_base[x];
    while (s->hsz[x] > 0) {
        if (s->rims[h[0]].cnt == 1) return h[0];
        heap_pop(s, x); /* counts only fall: an entry that left 1 never returns to it */
    }
    return -1;
}

/* ---------------------------------------------------------------- fan of a centre */

static void build(State *s, i32 x) {
    i32 base = s->start[x], deg = s->start[x + 1] - base;
    const i32 *F = s->faces;
    Pair *pp = s->scratch_pairs;
    i32 m = 0;
    for (i32 k = 0; k < deg; k++) {
        i32 fi = s->inc[base + k];
        if (s->visited[fi]) continue;
        i32 a = F[3 * (int64_t)fi], b = F[3 * (int64_t)fi + 1], c = F[3 * (int64_t)fi + 2];
        i32 u, v;
        if (a == x) {
            u = b;
            v = c;
        } else if (b == x) {
            u = c;
            v = a;
        } else {
            u = a;
            v = b;
        }
        pp[m].u = u < v ? u : v;
        pp[m].v = u < v ? v : u;
        pp[m].f = fi;
        m++;
    }
    sort_pairs(pp, m);
    i32 sb = s->slot_top;
    s->slot_top += m;
    s->slot_base[x] = sb;
    s->phead[x] = sb;
    Slot *S = s->slots + sb;
    for (i32 k = m - 1; k >= 0; k--) {
        i32 fi = pp[k].f;
        S[k].u = pp[k].u;
        S[k].v = pp[k].v;
        S[k].f = fi;
        /* runs of equal (u, v), i.e. duplicates of one triangle: the last decides orientation */
        int last = k == m - 1 || pp[k].u != pp[k + 1].u || pp[k].v != pp[k + 1].v;
        S[k].runend = last ? sb + k : S[k + 1].runend;
        const i32 *fc = F + 3 * (int64_t)fi;
        i32 j = fc[0] == x ? 0 : (fc[1] == x ? 1 : 2);
        s->slot_of[3 * (int64_t)fi + j] = sb + k;
    }
    /* rim entries: occurrences (rim vertex, sorted position), grouped by rim vertex */
    int64_t *keys = s->scratch_keys;
    for (i32 k = 0; k < m; k++) {
        keys[2 * k] = ((int64_t)pp[k].u << 32) | (uint32_t)k;
        keys[2 * k + 1] = ((int64_t)pp[k].v << 32) | (uint32_t)k;
    }
    sort_keys(keys, 2 * m);
    i32 rb = s->rim_top, ob = s->occ_top, nr = 0;
    s->occ_top += 2 * m;
    s->rim_base[x] = rb;
    s->hsz[x] = 0;
    Rim *R = s->rims;
    for (i32 q = 0; q < 2 * m; q++) {
        i32 r = (i32)(keys[q] >> 32), k = (i32)(keys[q] & 0xffffffff);
        if (q == 0 || r != (i32)(keys[q - 1] >> 32)) {
            Rim *e = &R[rb + nr++];
            e->vert = r;
            e->cnt = 0;
            e->head = e->end = ob + q;
        }
        i32 e = rb + nr - 1;
        s->occ[ob + q] = sb + k;
        R[e].end++;
        R[e].cnt++;
        if (S[k].u == r) S[k].eu = e;
        else S[k].ev = e;
    }
    s->rim_top += nr;
    for (i32 q = 0; q < nr; q++)
        if (R[rb + q].cnt == 1) heap_push(s, x, rb + q);
}

static void visit(State *s, i32 fi) {
    s->visited[fi] = 1;
    for (int j = 0; j < 3; j++) {
        i32 x = s->faces[3 * (int64_t)fi + j];
        s->counts[x]--;
        if (s->slot_base[x] < 0) continue;
        const Slot *p = &s->slots[s->slot_of[3 * (int64_t)fi + j]];
        if (--s->rims[p->eu].cnt == 1) heap_push(s, x, p->eu);
        if (--s->rims[p->ev].cnt == 1) heap_push(s, x, p->ev);
    }
}

/* ---------------------------------------------------------------- aggregation */

typedef struct {
    i32 *verts; /* all patches' vertices, concatenated */
    i32 *lens;  /* vertices per patch */
    i32 nverts, npatches;
} Patches;

static void state_free(State *s) {
    free(s->counts);
    free(s->start);
    free(s->inc);
    free(s->visited);
    free(s->slot_base);
    free(s->phead);
    free(s->rim_base);
    free(s->hsz);
    free(s->slot_of);
    free(s->slots);
    free(s->rims);
    free(s->occ);
    free(s->heap);
    free(s->scratch_pairs);
    free(s->scratch_keys);
}

/* 0 on success, -1 out of memory. out->verts needs room for nf + 2 * npatches <= 3 nf. */
static int aggregate(const i32 *faces, i32 nf, i32 nv, Patches *out) {
    State st;
    memset(&st, 0, sizeof st);
    State *s = &st;
    int64_t n3 = 3 * (int64_t)nf;
    s->nf = nf;
    s->nv = nv;
    s->faces = faces;
#define ALLOC(ptr, n, zero)                                                       \
    do {                                                                          \
        size_t cnt_ = (size_t)(n) > 0 ? (size_t)(n) : 1;                         \
        ptr = zero ? calloc(cnt_, sizeof *(ptr)) : malloc(cnt_ * sizeof *(ptr)); \
        if (!ptr) goto oom;                                                       \
    } while (0)
    ALLOC(s->counts, nv, 1);
    ALLOC(s->start, (int64_t)nv + 1, 1);
    ALLOC(s->inc, n3, 0);
    ALLOC(s->visited, nf, 1);
    ALLOC(s->slot_base, nv, 0);
    ALLOC(s->phead, nv, 0);
    ALLOC(s->rim_base, nv, 0);
    ALLOC(s->hsz, nv, 1);
    ALLOC(s->slot_of, n3, 0);
    /* worst cases; malloc'd pages that are never touched cost nothing */
    ALLOC(s->slots, n3, 0);
    ALLOC(s->rims, 2 * n3, 0);
    ALLOC(s->occ, 2 * n3, 0);
    ALLOC(s->heap, 2 * n3, 0);

    for (int64_t k = 0; k < n3; k++) s->counts[faces[k]]++;
    i32 maxdeg = 0;
    for (i32 x = 0; x < nv; x++) {
        s->start[x + 1] = s->start[x] + s->counts[x];
        if (s->counts[x] > maxdeg) maxdeg = s->counts[x];
        s->slot_base[x] = -1;
    }
    ALLOC(s->scratch_pairs, maxdeg, 0);
    ALLOC(s->scratch_keys, 2 * (int64_t)maxdeg, 0);
    {
        i32 *fill = s->phead; /* borrowed as a cursor; build() sets phead */
        for (i32 x = 0; x < nv; x++) fill[x] = s->start[x];
        for (int64_t k = 0; k < n3; k++) s->inc[fill[faces[k]]++] = (i32)(k / 3);
    }
#undef ALLOC

    i32 nxt = 0, nverts = 0, npatches = 0;
    i32 *V = out->verts;
    const Slot *S = s->slots;
    const Rim *R = s->rims;
    for (;;) {
        while (nxt < nf && s->visited[nxt]) nxt++;
        if (nxt == nf) break;
        /* 2. centre: the corner with the most unvisited faces, ties to the earliest */
        const i32 *fc = faces + 3 * (int64_t)nxt;
        i32 centre = fc[0];
        if (s->counts[fc[1]] > s->counts[centre]) centre = fc[1];
        if (s->counts[fc[2]] > s->counts[centre]) centre = fc[2];
        if (s->slot_base[centre] < 0) build(s, centre);
        /* 4. start: smallest rim vertex in exactly one pair, else u of the first pair */
        i32 cur_e = heap_min(s, centre), cur;
        if (cur_e >= 0) {
            cur = R[cur_e].vert;
        } else {
            i32 p = s->phead[centre];
            while (s->visited[S[p].f]) p++;
            s->phead[centre] = p;
            cur = S[p].u;
            cur_e = S[p].eu;
        }
        i32 pstart = nverts;
        V[nverts++] = centre;
        V[nverts++] = cur;
        i32 decider = -1;
        /* 5. walk: from the last rim vertex, its first unused pair */
        for (;;) {
            Rim *e = &s->rims[cur_e];
            i32 h = e->head;
            while (h < e->end && s->visited[S[s->occ[h]].f]) h++;
            e->head = h;
            if (h == e->end) break;
            const Slot *p = &S[s->occ[h]];
            /* 6. the decider: the last face (in face order) unvisited at patch start with the
             * same (u, v) as the first walked pair. A walk always takes the first unvisited
             * of a run of duplicates, so the visited ones of a run are a prefix: the run's
             * last pair is unvisited (p is) and is the decider. */
            if (decider < 0) decider = S[p->runend].f;
            visit(s, p->f);
            if (p->u == cur) {
                cur = p->v;
                cur_e = p->ev;
            } else {
                cur = p->u;
                cur_e = p->eu;
            }
            V[nverts++] = cur;
        }
        /* orientation: (centre, rim0, rim1) must be a rotation of the decider's corners */
        i32 r0 = V[pstart + 1], r1 = V[pstart + 2];
        const i32 *d = faces + 3 * (int64_t)decider;
        int same = (d[0] == centre && d[1] == r0 && d[2] == r1) ||
                   (d[0] == r0 && d[1] == r1 && d[2] == centre) ||
                   (d[0] == r1 && d[1] == centre && d[2] == r0);
        if (!same) {
            for (i32 i = pstart + 1, j = nverts - 1; i < j; i++, j--) {
                i32 t = V[i];
                V[i] = V[j];
                V[j] = t;
            }
        }
        out->lens[npatches++] = nverts - pstart;
    }
    out->nverts = nverts;
    out->npatches = npatches;
    state_free(s);
    return 0;
oom:
    state_free(s);
    return -1;
}

/* ---------------------------------------------------------------- Python interface */

static int get_i32(PyObject *obj, Py_buffer *view, const char *what) {
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    const char *fmt = view->format ? view->format : "B";
    if (*fmt == '<' || *fmt == '=' || *fmt == '@') fmt++;
    if (view->itemsize != 4 || (strcmp(fmt, "i") != 0 && strcmp(fmt, "l") != 0)) {
        PyErr_Format(PyExc_TypeError, "%s must be a C-contiguous int32 buffer", what);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

/* faces in [0, nv), then no repeated corner; returns -1 with ValueError set otherwise */
static int check_faces(const i32 *f, i32 nf, i32 nv) {
    for (int64_t k = 0; k < 3 * (int64_t)nf; k++) {
        if (f[k] < 0 || f[k] >= nv) {
            PyErr_Format(PyExc_ValueError, "face %d has a vertex index outside [0, %d)",
                         (int)(k / 3), nv);
            return -1;
        }
    }
    for (i32 i = 0; i < nf; i++) {
        i32 a = f[3 * (int64_t)i], b = f[3 * (int64_t)i + 1], c = f[3 * (int64_t)i + 2];
        if (a == b || b == c || a == c) {
            PyErr_Format(PyExc_ValueError, "face %d repeats a vertex (degenerate)", i);
            return -1;
        }
    }
    return 0;
}

static int alloc_patches(Patches *p, i32 nf) {
    size_t n = nf > 0 ? (size_t)nf : 1;
    p->verts = malloc(3 * n * sizeof(i32));
    p->lens = malloc(n * sizeof(i32));
    if (!p->verts || !p->lens) {
        free(p->verts);
        free(p->lens);
        PyErr_NoMemory();
        return -1;
    }
    return 0;
}

static PyObject *py_patches(PyObject *self, PyObject *args) {
    PyObject *fobj;
    int nv;
    if (!PyArg_ParseTuple(args, "Oi", &fobj, &nv)) return NULL;
    if (nv < 0) {
        PyErr_SetString(PyExc_ValueError, "nv must be >= 0");
        return NULL;
    }
    Py_buffer fb;
    if (get_i32(fobj, &fb, "faces") < 0) return NULL;
    i32 nf = (i32)(fb.len / 12);
    PyObject *result = NULL;
    Patches pt;
    if (fb.len / 12 > MAX_FACES) {
        PyErr_SetString(PyExc_ValueError, "too many faces for the C codec");
        goto done;
    }
    if (check_faces(fb.buf, nf, nv) < 0 || alloc_patches(&pt, nf) < 0) goto done;
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = aggregate(fb.buf, nf, nv, &pt);
    Py_END_ALLOW_THREADS
    if (rc < 0) {
        PyErr_NoMemory();
        goto freept;
    }
    result = PyList_New(pt.npatches);
    if (!result) goto freept;
    for (i32 i = 0, pos = 0; i < pt.npatches; pos += pt.lens[i], i++) {
        PyObject *lst = PyList_New(pt.lens[i]);
        if (!lst) {
            Py_CLEAR(result);
            goto freept;
        }
        for (i32 k = 0; k < pt.lens[i]; k++)
            PyList_SET_ITEM(lst, k, PyLong_FromLong(pt.verts[pos + k]));
        PyList_SET_ITEM(result, i, lst);
    }
freept:
    free(pt.verts);
    free(pt.lens);
done:
    PyBuffer_Release(&fb);
    return result;
}

static PyObject *py_encode(PyObject *self, PyObject *args) {
    PyObject *vobj, *fobj;
    int bs, os;
    if (!PyArg_ParseTuple(args, "OOii", &vobj, &fobj, &bs, &os)) return NULL;
    if (bs <= 0 || os <= 0 || (int64_t)bs * os > 1 << 20) {
        PyErr_SetString(PyExc_ValueError, "block_size and offset_size must be positive");
        return NULL;
    }
    Py_buffer vb, fb;
    if (get_i32(vobj, &vb, "vertices") < 0) return NULL;
    if (get_i32(fobj, &fb, "faces") < 0) {
        PyBuffer_Release(&vb);
        return NULL;
    }
    PyObject *result = NULL;
    i32 nv = (i32)(vb.len / 12), nf = (i32)(fb.len / 12), res = bs * os;
    const i32 *v = vb.buf;
    i32 *blocks = NULL, *offsets = NULL;
    Patches pt = {0};
    if (fb.len / 12 > MAX_FACES || vb.len / 12 > MAX_FACES) {
        PyErr_SetString(PyExc_ValueError, "too many faces or vertices for the C codec");
        goto done;
    }
    for (int64_t k = 0; k < 3 * (int64_t)nv; k++) {
        if (v[k] < 0 || v[k] >= res) {
            PyErr_Format(PyExc_ValueError, "vertex coordinates must lie in [0, %d)", res);
            goto done;
        }
    }
    if (check_faces(fb.buf, nf, nv) < 0 || alloc_patches(&pt, nf) < 0) goto done;
    blocks = malloc((nv > 0 ? nv : 1) * sizeof(i32));
    offsets = malloc((nv > 0 ? nv : 1) * sizeof(i32));
    /* at most 2 tokens per emitted vertex, nf + 2 * patches <= 3 nf vertices */
    result = PyByteArray_FromStringAndSize(NULL, 6 * (Py_ssize_t)nf * 4);
    if (!blocks || !offsets || !result) {
        Py_CLEAR(result);
        PyErr_NoMemory();
        goto done;
    }
    const i32 nb = bs * bs * bs, off0 = nb, ps0 = nb + os * os * os;
    for (i32 i = 0; i < nv; i++) {
        i32 x = v[3 * i], y = v[3 * i + 1], z = v[3 * i + 2];
        blocks[i] = ((x / os) * bs + y / os) * bs + z / os;
        offsets[i] = off0 + ((x % os) * os + y % os) * os + z % os;
    }
    i32 *out = (i32 *)PyByteArray_AS_STRING(result);
    Py_ssize_t n = 0;
    int rc;
    Py_BEGIN_ALLOW_THREADS
    rc = aggregate(fb.buf, nf, nv, &pt);
    if (rc == 0) {
        for (i32 i = 0, pos = 0; i < pt.npatches; pos += pt.lens[i], i++) {
            i32 c = pt.verts[pos], prev = blocks[c];
            out[n++] = i == 0 ? prev : ps0 + prev;
            out[n++] = offsets[c];
            int force = i > 0; /* the first rim vertex after a patch-start repeats its block */
            for (i32 k = 1; k < pt.lens[i]; k++) {
                i32 x = pt.verts[pos + k], b = blocks[x];
                if (force || b != prev) {
                    out[n++] = b;
                    prev = b;
                    force = 0;
                }
                out[n++] = offsets[x];
            }
        }
    }
    Py_END_ALLOW_THREADS
    if (rc < 0) {
        Py_CLEAR(result);
        PyErr_NoMemory();
        goto done;
    }
    if (PyByteArray_Resize(result, n * 4) < 0) Py_CLEAR(result);
done:
    free(blocks);
    free(offsets);
    free(pt.verts);
    free(pt.lens);
    PyBuffer_Release(&vb);
    PyBuffer_Release(&fb);
    return result;
}

static PyMethodDef methods[] = {
    {"patches", py_patches, METH_VARARGS,
     "patches(faces, nv) -> list of [centre, rim...]; faces: C-contiguous int32 (F, 3)."},
    {"encode", py_encode, METH_VARARGS,
     "encode(vertices, faces, block_size, offset_size) -> bytearray of int32 tokens;\n"
     "vertices (V, 3) and faces (F, 3) as C-contiguous int32."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_bpt", "C fast path of bptdata.codec (patches and encode).", -1,
    methods,
};

PyMODINIT_FUNC PyInit__bpt(void) { return PyModule_Create(&module); }
