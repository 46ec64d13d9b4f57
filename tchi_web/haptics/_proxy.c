/* The god-object's hot path, compiled: segment casts on a triangle grid and the proxy's
 * constraint solve (tchi_web.haptics.render.ProxyMesh, tchi_web.haptics.mesh.MeshIndex).
 *
 * One servo tick moves the proxy from where it was towards the device point x, only along
 * segments cast against every face of the mesh, so it never crosses a face. The rule, its
 * tolerances and their reasons are documented in render.py's ProxyMesh._constrain; this file
 * is that rule in C, because a tick makes up to a few dozen casts and Python spends 50-300 us
 * on them where C spends 1-5 us.
 *
 * Units: metres. Arrays come from numpy through the buffer protocol (no numpy headers):
 *   vertices (V, 3) float64, faces (F, 3) int64, face_data (F, 12) float64 (normal, offset,
 *   dual vectors: see MeshIndex), neighbours (F, 3) int64 (-1 at a border), convex (F, 3) bool,
 *   vertex_faces as CSR (V + 1 starts, ids), the grid as sorted linear cell keys, CSR starts and
 *   face ids.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>

#include "_proxy_api.h"

/* The tolerances (ON_FACE_M, PLANE_M, BARY_TOL, GRID_PAD_M) are tchi_web.haptics.mesh's,
 * given to the kernel when it is built: one definition, in Python, with its reasons. */
#define MAX_MET 1024
#define MAX_PATCH 256 /* faces a settling proxy looks at */    /* faces remembered in one tick */
#define N_VIEWS 10

typedef struct {
    PyObject_HEAD
    Py_buffer views[N_VIEWS];
    int n_views;
    const double *v;
    const int64_t *f;
    const double *fd;
    const int64_t *nb;
    const uint8_t *convex;
    const int64_t *vf_start;
    const int64_t *vf;
    const int64_t *cell_key;
    const int64_t *cell_start;
    const int64_t *cell_faces;
    Py_ssize_t nv, nf, ncells;
    double origin[3];
    double cell;
    int64_t dims[3];
    int max_steps;
    double on_face; /* ON_FACE_M: a point this close below a face's plane is on it (m) */
    double plane;   /* PLANE_M: a goal this close to a face's plane is held by that face (m) */
    double bary;    /* BARY_TOL: barycentric slack of "inside the triangle" (dimensionless) */
    double pad;     /* GRID_PAD_M: cells and faces' boxes are widened this much (m) */
} Kernel;

typedef struct {
    double x, y, z;
} V3;

static inline double dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
static inline V3 sub(V3 a, V3 b) { return (V3){a.x - b.x, a.y - b.y, a.z - b.z}; }
static inline V3 add_scaled(V3 a, double s, V3 d) {
    return (V3){a.x + s * d.x, a.y + s * d.y, a.z + s * d.z};
}
static inline V3 lerp(V3 a, V3 b, double s) { return add_scaled(a, s, sub(b, a)); }
static inline double dist(V3 a, V3 b) { V3 d = sub(a, b); return sqrt(dot(d, d)); }
static inline V3 cross(V3 a, V3 b) {
    return (V3){a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}

static inline V3 normal_of(const Kernel *k, int64_t face) {
    const double *d = k->fd + 12 * face;
    return (V3){d[0], d[1], d[2]};
}
static inline double height(const Kernel *k, int64_t face, V3 q) {
    const double *d = k->fd + 12 * face;
    return d[0] * q.x + d[1] * q.y + d[2] * q.z - d[3];
}
static inline V3 vertex(const Kernel *k, int64_t i) {
    const double *p = k->v + 3 * i;
    return (V3){p[0], p[1], p[2]};
}
/* Barycentric weights (w0, w1, w2) of q projected into the face's plane. */
static inline void bary(const Kernel *k, int64_t face, V3 q, double w[3]) {
    const double *d = k->fd + 12 * face;
    double u = d[4] * q.x + d[5] * q.y + d[6] * q.z - d[7];
    double v = d[8] * q.x + d[9] * q.y + d[10] * q.z - d[11];
    w[0] = 1.0 - u - v;
    w[1] = u;
    w[2] = v;
}
static inline int contains(const Kernel *k, int64_t face, V3 q) {
    double w[3];
    bary(k, face, q, w);
    return w[1] >= -k->bary && w[2] >= -k->bary && w[1] + w[2] <= 1.0 + k->bary;
}
static inline int in_list(const int64_t *list, int n, int64_t x) {
    for (int i = 0; i < n; i++)
        if (list[i] == x) return 1;
    return 0;
}

/* ------------------------------------------------------------------ casts */

static Py_ssize_t find_cell(const Kernel *k, int64_t key) {
    Py_ssize_t lo = 0, hi = k->ncells;
    while (lo < hi) {
        Py_ssize_t mid = (lo + hi) / 2;
        if (k->cell_key[mid] < key)
            lo = mid + 1;
        else
            hi = mid;
    }
    return (lo < k->ncells && k->cell_key[lo] == key) ? lo : -1;
}

/* Does the segment a + t (b - a), 0 <= t <= 1, meet the box [lo, hi]? (slab test) */
static int segment_meets_box(V3 a, V3 b, const double lo[3], const double hi[3]) {
    double t0 = 0.0, t1 = 1.0;
    double pa[3] = {a.x, a.y, a.z}, d[3] = {b.x - a.x, b.y - a.y, b.z - a.z};
    for (int i = 0; i < 3; i++) {
        if (d[i] == 0.0) {
            if (pa[i] < lo[i] || pa[i] > hi[i]) return 0;
            continue;
        }
        double ta = (lo[i] - pa[i]) / d[i], tb = (hi[i] - pa[i]) / d[i];
        if (ta > tb) { double t = ta; ta = tb; tb = t; }
        if (ta > t0) t0 = ta;
        if (tb < t1) t1 = tb;
        if (t0 > t1) return 0;
    }
    return 1;
}

/* First entry of the segment a -> b into the surface: a face whose plane a is on or outside
 * (height >= -ON_FACE_M) and b is inside by more than ON_FACE_M, crossed within its triangle.
 * The same tolerance on both ends: a point at most ON_FACE_M inside is on the face, so a
 * segment ending there has not entered, and one starting there still enters when it goes on
 * (a touch-down landing a rounding error inside is caught on the next tick); and a goal
 * projected onto a plane, a rounding error below a coplanar face facing the other way (the
 * bottom of a box standing on a slab), does not enter that face.
 * Faces in skip are ignored. Returns 1 with *s (0..1) and *face, or 0. */
static int first_hit(const Kernel *k, V3 a, V3 b, const int64_t *skip, int n_skip, double *s_out,
                     int64_t *face_out) {
    double lo[3] = {fmin(a.x, b.x), fmin(a.y, b.y), fmin(a.z, b.z)};
    double hi[3] = {fmax(a.x, b.x), fmax(a.y, b.y), fmax(a.z, b.z)};
    int64_t c0[3], c1[3];
    for (int i = 0; i < 3; i++) {  /* cell ranges, clamped in double first (NaN, huge) */
        double first = floor((lo[i] - k->origin[i]) / k->cell);
        double last = floor((hi[i] - k->origin[i]) / k->cell);
        if (!(last >= 0.0) || !(first < (double)k->dims[i])) return 0;
        c0[i] = first < 0.0 ? 0 : (int64_t)first;
        c1[i] = last >= (double)k->dims[i] ? k->dims[i] - 1 : (int64_t)last;
    }
    int multi = (c0[0] != c1[0]) || (c0[1] != c1[1]) || (c0[2] != c1[2]);
    V3 d = sub(b, a);
    double best = INFINITY;
    int64_t best_face = -1;
    for (int64_t i = c0[0]; i <= c1[0]; i++)
        for (int64_t j = c0[1]; j <= c1[1]; j++)
            for (int64_t m = c0[2]; m <= c1[2]; m++) {
                if (multi) {
                    double blo[3] = {k->origin[0] + i * k->cell - k->pad,
                                     k->origin[1] + j * k->cell - k->pad,
                                     k->origin[2] + m * k->cell - k->pad};
                    double side = k->cell + 2.0 * k->pad;
                    double bhi[3] = {blo[0] + side, blo[1] + side, blo[2] + side};
                    if (!segment_meets_box(a, b, blo, bhi)) continue;
                }
                Py_ssize_t c = find_cell(k, (i * k->dims[1] + j) * k->dims[2] + m);
                if (c < 0) continue;
                for (int64_t e = k->cell_start[c]; e < k->cell_start[c + 1]; e++) {
                    int64_t face = k->cell_faces[e];
                    double ha = height(k, face, a), hb = height(k, face, b);
                    if (!(ha >= -k->on_face && hb < -k->on_face)) continue;
                    double drop = ha - hb;
                    double s = (drop > 0.0 && ha > 0.0) ? ha / drop : 0.0;
                    if (s >= best || (s == best && face >= best_face)) continue;
                    if (in_list(skip, n_skip, face)) continue;
                    double w[3];
                    bary(k, face, add_scaled(a, s, d), w);
                    if (w[1] >= -k->bary && w[2] >= -k->bary && w[1] + w[2] <= 1.0 + k->bary) {
                        best = s;
                        best_face = face;
                    }
                }
            }
    if (best_face < 0) return 0;
    *s_out = best;
    *face_out = best_face;
    return 1;
}

/* Where the segment a -> b (in the face's plane, a inside) leaves the triangle: the point
 * a + lam (b - a) on the edge opposite vertex *edge. 0 when b is inside. */
static int exit_edge(const Kernel *k, int64_t face, V3 a, V3 b, double *lam_out, int *edge) {
    double wa[3], wb[3];
    bary(k, face, a, wa);
    bary(k, face, b, wb);
    int found = 0;
    for (int e = 0; e < 3; e++) {
        if (wb[e] < -1e-12) {
            double drop = wa[e] - wb[e];
            double lam = drop > 0.0 ? fmax(wa[e], 0.0) / drop : 0.0;
            if (!found || lam < *lam_out) {
                *lam_out = lam;
                *edge = e;
                found = 1;
            }
        }
    }
    return found;
}

/* --------------------------------------------------------------- projections */

/* Closest point to x on the intersection of the planes of the given faces (1-3); 0 when two
 * of them are parallel. */
static int project_equalities(const Kernel *k, V3 x, const int64_t *faces, int n, V3 *out) {
    if (n == 1) {
        *out = add_scaled(x, -height(k, faces[0], x), normal_of(k, faces[0]));
        return 1;
    }
    if (n == 2) {
        V3 n1 = normal_of(k, faces[0]), n2 = normal_of(k, faces[1]);
        double r1 = -height(k, faces[0], x), r2 = -height(k, faces[1], x);
        double c = dot(n1, n2), det = 1.0 - c * c;
        if (det < 1e-10) return 0;
        double a1 = (r1 - c * r2) / det, a2 = (r2 - c * r1) / det;
        *out = add_scaled(add_scaled(x, a1, n1), a2, n2);
        return 1;
    }
    V3 a = normal_of(k, faces[0]), b = normal_of(k, faces[1]), c = normal_of(k, faces[2]);
    double oa = k->fd[12 * faces[0] + 3], ob = k->fd[12 * faces[1] + 3],
           oc = k->fd[12 * faces[2] + 3];
    V3 bc = cross(b, c), ca = cross(c, a), ab = cross(a, b);
    double det = dot(a, bc);
    if (fabs(det) < 1e-9) return 0;
    *out = (V3){(oa * bc.x + ob * ca.x + oc * ab.x) / det, (oa * bc.y + ob * ca.y + oc * ab.y) / det,
                (oa * bc.z + ob * ca.z + oc * ab.z) / det};
    return 1;
}

static int feasible(const Kernel *k, V3 q, const int64_t *faces, int n) {
    for (int i = 0; i < n; i++)
        if (height(k, faces[i], q) < -k->on_face) return 0;
    return 1;
}

/* Closest point to x in the intersection of the half-spaces outside the faces' planes (1-3):
 * convex, so unique; a single plane's projection that keeps the others is optimal, otherwise
 * the nearest feasible projection onto two planes' line or the three planes' point is. */
static V3 project_half_spaces(const Kernel *k, V3 x, const int64_t *faces, int n) {
    if (feasible(k, x, faces, n)) return x;
    for (int i = 0; i < n; i++) {
        double r = -height(k, faces[i], x);
        if (r > 0.0) {
            V3 q = add_scaled(x, r, normal_of(k, faces[i]));
            if (feasible(k, q, faces, n)) return q;
        }
    }
    static const int subsets3[4][3] = {{0, 1, -1}, {0, 2, -1}, {1, 2, -1}, {0, 1, 2}};
    V3 best = x;
    double best_d2 = INFINITY;
    int count = n == 3 ? 4 : n == 2 ? 1 : 0;
    for (int s = 0; s < count; s++) {
        int64_t sub_faces[3];
        int m = 0;
        for (int i = 0; i < 3; i++)
            if (subsets3[s][i] >= 0) sub_faces[m++] = faces[subsets3[s][i]];
        V3 q;
        if (project_equalities(k, x, sub_faces, m, &q) && feasible(k, q, faces, n)) {
            V3 dq = sub(q, x);
            double d2 = dot(dq, dq);
            if (d2 < best_d2) {
                best = q;
                best_d2 = d2;
            }
        }
    }
    return best;
}

/* Closest point to p on triangle abc (Voronoi regions of vertices, edges, face). *region is
 * 0 inside, 1-3 at vertex a, b, c, 4 on edge ab, 5 on edge ac, 6 on edge bc. */
static V3 closest_on_triangle(V3 p, V3 a, V3 b, V3 c, int *region) {
    V3 ab = sub(b, a), ac = sub(c, a), ap = sub(p, a);
    double d1 = dot(ab, ap), d2 = dot(ac, ap);
    if (d1 <= 0 && d2 <= 0) return *region = 1, a;
    V3 bp = sub(p, b);
    double d3 = dot(ab, bp), d4 = dot(ac, bp);
    if (d3 >= 0 && d4 <= d3) return *region = 2, b;
    double vc = d1 * d4 - d3 * d2;
    if (vc <= 0 && d1 >= 0 && d3 <= 0) return *region = 4, add_scaled(a, d1 / (d1 - d3), ab);
    V3 cp = sub(p, c);
    double d5 = dot(ab, cp), d6 = dot(ac, cp);
    if (d6 >= 0 && d5 <= d6) return *region = 3, c;
    double vb = d5 * d2 - d1 * d6;
    if (vb <= 0 && d2 >= 0 && d6 <= 0) return *region = 5, add_scaled(a, d2 / (d2 - d6), ac);
    double va = d3 * d6 - d5 * d4;
    if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0)
        return *region = 6, add_scaled(b, (d4 - d3) / ((d4 - d3) + (d5 - d6)), sub(c, b));
    double denom = 1.0 / (va + vb + vc);
    *region = 0;
    return add_scaled(add_scaled(a, vb * denom, ab), vc * denom, ac);
}

/* ------------------------------------------------------------- the proxy */

/* Part of face f lies outside g's plane: f and g make an inner (concave) corner. */
static int inner(const Kernel *k, int64_t f, int64_t g) {
    for (int i = 0; i < 3; i++)
        if (height(k, g, vertex(k, k->f[3 * f + i])) > k->on_face) return 1;
    return 0;
}

static int add_face(int64_t *patch, int n, int64_t face) {
    if (n >= MAX_PATCH || in_list(patch, n, face)) return n;
    patch[n++] = face;
    return n;
}

static int add_fan(const Kernel *k, int64_t *patch, int n, int64_t v) {
    for (int64_t i = k->vf_start[v]; i < k->vf_start[v + 1]; i++) n = add_face(patch, n, k->vf[i]);
    return n;
}

/* The walk turns round an edge or vertex: the nearest point to x on the surface around the
 * proxy. It starts from the faces met and the fan of the vertex (of the last face met) nearest
 * the proxy, and grows that patch while its nearest point lies on the patch's rim (across the
 * edge, or round the vertex, it lies on), so it ends at a true local minimum of the distance. */
static V3 settle(const Kernel *k, V3 current, V3 x, const int64_t *met, int n_met,
                 int64_t *face_out) {
    int64_t patch[MAX_PATCH];
    int n = 0;
    for (int i = 0; i < n_met; i++) n = add_face(patch, n, met[i]);
    int64_t last = met[n_met - 1], near = k->f[3 * last];
    double near_d = INFINITY;
    for (int i = 0; i < 3; i++) {
        int64_t vi = k->f[3 * last + i];
        double dv = dist(vertex(k, vi), current);
        if (dv < near_d) {
            near_d = dv;
            near = vi;
        }
    }
    n = add_fan(k, patch, n, near);
    V3 best = x;
    int done = 0;
    for (int round = 0; round < MAX_PATCH && !done; round++) {
        double best_d2 = INFINITY;
        int best_region = 0;
        int64_t best_face = -1;
        for (int i = 0; i < n; i++) {
            const int64_t *fv = k->f + 3 * patch[i];
            int region;
            V3 q = closest_on_triangle(x, vertex(k, fv[0]), vertex(k, fv[1]), vertex(k, fv[2]),
                                       &region);
            V3 dq = sub(q, x);
            double d2 = dot(dq, dq);
            if (d2 < best_d2) {
                best = q;
                best_d2 = d2;
                best_face = patch[i];
                best_region = region;
            }
        }
        *face_out = best_face;
        const int64_t *fv = k->f + 3 * best_face;
        int before = n;
        if (best_region >= 1 && best_region <= 3) {
            n = add_fan(k, patch, n, fv[best_region - 1]);
        } else if (best_region >= 4) {  /* edge ab, ac or bc: the face across it */
            static const int opposite[3] = {2, 1, 0};
            int64_t across = k->nb[3 * best_face + opposite[best_region - 4]];
            if (across >= 0) n = add_face(patch, n, across);
        }
        done = n == before;
    }
    /* the patch is one sheet: another part (a box standing on it) may still be in the way */
    double s;
    int64_t g;
    if (first_hit(k, current, best, patch, n, &s, &g)) {
        *face_out = g;
        return lerp(current, best, s);
    }
    return best;
}

/* Keep the faces whose plane q is on. */
static int on_planes(const Kernel *k, V3 q, int64_t *faces, int n) {
    int m = 0;
    for (int i = 0; i < n; i++)
        if (fabs(height(k, faces[i], q)) < k->plane) faces[m++] = faces[i];
    return m;
}

/* Append g to faces, keeping the last `keep` others (no duplicate). */
static int push_face(int64_t *faces, int n, int64_t g, int keep) {
    int64_t tmp[4];
    int m = 0;
    for (int i = 0; i < n; i++)
        if (faces[i] != g) tmp[m++] = faces[i];
    int start = m > keep ? m - keep : 0, out = 0;
    for (int i = start; i < m; i++) faces[out++] = tmp[i];
    faces[out++] = g;
    return out;
}

/* One tick: move the proxy p towards x; the goal and the faces holding it (0-3). */
static V3 constrain(const Kernel *k, V3 p, V3 x, int64_t *faces_out, int *n_out) {
    V3 current = p, target = x;
    int64_t faces[4], skip[4], walked[MAX_MET], met[MAX_MET];
    int n_faces = 0, n_skip = 0, n_walked = 0, n_met = 0, released = 0;
    for (int step = 0; step < k->max_steps; step++) {
        int64_t cast_skip[8];
        int n_cast = 0;
        for (int i = 0; i < n_faces; i++) cast_skip[n_cast++] = faces[i];
        for (int i = 0; i < n_skip; i++) cast_skip[n_cast++] = skip[i];
        n_skip = 0;
        double s;
        int64_t g;
        if (first_hit(k, current, target, cast_skip, n_cast, &s, &g)) {
            int at_once = s * dist(current, target) < k->on_face;
            if (at_once && in_list(met, n_met, g) && !released) goto turn;  /* on the spot */
            if (n_met < MAX_MET) met[n_met++] = g;
            int64_t kept[4];
            int n_kept = 0;
            for (int i = 0; i < n_faces; i++) {
                if (inner(k, faces[i], g))
                    kept[n_kept++] = faces[i];
                else if (at_once && n_walked < MAX_MET)
                    walked[n_walked++] = faces[i];  /* on a convex edge or vertex, into g */
            }
            current = lerp(current, target, s);
            n_faces = push_face(kept, n_kept, g, 2);
            for (int i = 0; i < n_faces; i++) faces[i] = kept[i];
            target = project_half_spaces(k, x, faces, n_faces);
            n_faces = on_planes(k, target, faces, n_faces);
            if (n_faces == 0) target = x;
            continue;
        }
        if (n_faces == 0) goto settled;
        double lam = INFINITY;
        int64_t f = -1;
        int edge = -1;
        for (int i = 0; i < n_faces; i++) {
            double l = 0.0;
            int e = 0;
            if (!contains(k, faces[i], target) && exit_edge(k, faces[i], current, target, &l, &e)) {
                if (l < lam || (l == lam && (faces[i] < f || (faces[i] == f && e < edge)))) {
                    lam = l;
                    f = faces[i];
                    edge = e;
                }
            }
        }
        if (f < 0) goto settled;
        int64_t nb = k->nb[3 * f + edge];
        double len = dist(current, target);
        if (nb >= 0 && !released &&
            (in_list(walked, n_walked, nb) || (in_list(met, n_met, nb) && lam * len < k->on_face))) {
            if (n_met + 2 <= MAX_MET) {  /* back on a face it has left */
                met[n_met++] = f;
                met[n_met++] = nb;
            }
            goto turn;
        }
        current = lerp(current, target, lam);
        if (nb >= 0 && n_met < MAX_MET) met[n_met++] = nb;
        if (nb >= 0 && !k->convex[3 * f + edge]) {  /* a concave edge: the neighbour holds too */
            n_faces = push_face(faces, n_faces, nb, 2);
        } else {  /* over a convex edge or off an open border: f lets go */
            if (n_walked < MAX_MET) walked[n_walked++] = f;
            skip[n_skip++] = f;
            int m = 0;
            for (int i = 0; i < n_faces; i++)
                if (faces[i] != f) faces[m++] = faces[i];
            n_faces = m;
            if (nb >= 0 && height(k, nb, x) < 0.0) n_faces = push_face(faces, n_faces, nb, 2);
        }
        target = n_faces ? project_half_spaces(k, x, faces, n_faces) : x;
        n_faces = on_planes(k, target, faces, n_faces);
        if (n_faces == 0) target = x;
        continue;
    turn:  /* the walk turns on the spot, or comes back to a face it left */
        {
            int64_t face;
            V3 q = settle(k, current, x, met, n_met, &face);
            if (height(k, face, x) < -k->on_face) {
                faces_out[0] = face;
                *n_out = 1;
                return q;
            }
            /* x is outside the face nearest it: the finger has left the surface there, and
             * goes on free from that point (once a tick) */
            current = q;
            target = x;
            n_faces = 0;
            skip[0] = face;
            n_skip = 1;
            released = 1;
        }
    }
    /* out of steps: the proxy stays where it got to (outside every face) */
    *n_out = n_faces;
    for (int i = 0; i < n_faces; i++) faces_out[i] = faces[i];
    return current;
settled:
    *n_out = n_faces;
    for (int i = 0; i < n_faces; i++) faces_out[i] = faces[i];
    return target;
}

/* ------------------------------------------------------------- Python glue */

static int take_view(Kernel *self, PyObject *obj, const char *name, Py_ssize_t itemsize,
                     Py_ssize_t rows, Py_ssize_t cols, const void **out, Py_ssize_t *n_rows) {
    Py_buffer *view = &self->views[self->n_views];
    if (PyObject_GetBuffer(obj, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    self->n_views++;
    Py_ssize_t n = view->len / (view->itemsize ? view->itemsize : 1);
    if (view->itemsize != itemsize || (cols > 0 && n % cols != 0) ||
        (rows >= 0 && n != rows * (cols > 0 ? cols : 1))) {
        PyErr_Format(PyExc_ValueError, "kernel array %s has the wrong size or type", name);
        return -1;
    }
    *out = view->buf;
    if (n_rows) *n_rows = cols > 0 ? n / cols : n;
    return 0;
}

static void Kernel_dealloc(Kernel *self) {
    for (int i = 0; i < self->n_views; i++) PyBuffer_Release(&self->views[i]);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static int Kernel_init(Kernel *self, PyObject *args, PyObject *Py_UNUSED(kwds)) {
    PyObject *v, *f, *fd, *nb, *cv, *vfs, *vf, *ck, *cs, *cf;
    long long d0, d1, d2;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOO(ddd)d(LLL)i(dddd)", &v, &f, &fd, &nb, &cv, &vfs, &vf,
                          &ck, &cs, &cf, &self->origin[0], &self->origin[1], &self->origin[2],
                          &self->cell, &d0, &d1, &d2, &self->max_steps, &self->on_face,
                          &self->plane, &self->bary, &self->pad))
        return -1;
    if (self->n_views) return PyErr_SetString(PyExc_RuntimeError, "kernel already set up"), -1;
    self->dims[0] = d0;
    self->dims[1] = d1;
    self->dims[2] = d2;
    Py_ssize_t nf, nv, ncells, nstarts, nvf, ncf;
    if (take_view(self, v, "vertices", 8, -1, 3, (const void **)&self->v, &nv) ||
        take_view(self, f, "faces", 8, -1, 3, (const void **)&self->f, &nf) ||
        take_view(self, fd, "face_data", 8, nf, 12, (const void **)&self->fd, NULL) ||
        take_view(self, nb, "neighbours", 8, nf, 3, (const void **)&self->nb, NULL) ||
        take_view(self, cv, "convex", 1, nf, 3, (const void **)&self->convex, NULL) ||
        take_view(self, vfs, "vertex_face_starts", 8, nv + 1, 0, (const void **)&self->vf_start,
                  NULL) ||
        take_view(self, vf, "vertex_faces", 8, -1, 0, (const void **)&self->vf, &nvf) ||
        take_view(self, ck, "cell_keys", 8, -1, 0, (const void **)&self->cell_key, &ncells) ||
        take_view(self, cs, "cell_starts", 8, ncells + 1, 0, (const void **)&self->cell_start,
                  &nstarts) ||
        take_view(self, cf, "cell_faces", 8, -1, 0, (const void **)&self->cell_faces, &ncf))
        return -1;
    self->nv = nv;
    self->nf = nf;
    self->ncells = ncells;
    if (!(self->cell > 0.0) || !(self->on_face > 0.0) || !(self->plane > 0.0) ||
        !(self->bary > 0.0) || !(self->pad > 0.0) || self->max_steps < 1 || d0 < 1 || d1 < 1 ||
        d2 < 1) {
        PyErr_SetString(PyExc_ValueError, "kernel grid, tolerances or max_steps out of range");
        return -1;
    }
    return 0;
}

static int read_v3(PyObject *obj, V3 *out) {
    PyObject *seq = PySequence_Fast(obj, "a point must be a sequence of 3 floats");
    if (!seq) return -1;
    if (PySequence_Fast_GET_SIZE(seq) != 3) {
        Py_DECREF(seq);
        PyErr_SetString(PyExc_ValueError, "a point must have 3 coordinates");
        return -1;
    }
    PyObject **items = PySequence_Fast_ITEMS(seq);
    out->x = PyFloat_AsDouble(items[0]);
    out->y = PyFloat_AsDouble(items[1]);
    out->z = PyFloat_AsDouble(items[2]);
    Py_DECREF(seq);
    return PyErr_Occurred() ? -1 : 0;
}

static PyObject *point_tuple(V3 q) {
    return Py_BuildValue("(ddd)", q.x, q.y, q.z);
}

static int not_set_up(Kernel *self) {
    if (self->n_views < N_VIEWS) {
        PyErr_SetString(PyExc_RuntimeError, "kernel not set up");
        return 1;
    }
    return 0;
}

static PyObject *Kernel_constrain(Kernel *self, PyObject *const *args, Py_ssize_t nargs) {
    V3 p, x;
    if (not_set_up(self)) return NULL;
    if (nargs != 2) return PyErr_Format(PyExc_TypeError, "constrain(proxy, x) takes 2 points");
    if (read_v3(args[0], &p) || read_v3(args[1], &x)) return NULL;
    int64_t faces[4];
    int n = 0;
    V3 goal = constrain(self, p, x, faces, &n);
    PyObject *list = PyList_New(n);
    if (!list) return NULL;
    for (int i = 0; i < n; i++) PyList_SET_ITEM(list, i, PyLong_FromLongLong(faces[i]));
    PyObject *point = point_tuple(goal);
    if (!point) return Py_DECREF(list), NULL;
    return Py_BuildValue("(NN)", point, list);
}

static PyObject *Kernel_first_hit(Kernel *self, PyObject *const *args, Py_ssize_t nargs) {
    V3 a, b;
    int64_t skip[64];
    int n_skip = 0;
    if (not_set_up(self)) return NULL;
    if (nargs < 2 || nargs > 3)
        return PyErr_Format(PyExc_TypeError, "first_hit(a, b, skip=()) takes 2 or 3 arguments");
    if (read_v3(args[0], &a) || read_v3(args[1], &b)) return NULL;
    if (nargs == 3) {
        PyObject *seq = PySequence_Fast(args[2], "skip must be a sequence of face ids");
        if (!seq) return NULL;
        Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
        for (Py_ssize_t i = 0; i < n && n_skip < 64; i++)
            skip[n_skip++] = PyLong_AsLongLong(PySequence_Fast_GET_ITEM(seq, i));
        Py_DECREF(seq);
        if (PyErr_Occurred()) return NULL;
    }
    double s;
    int64_t face;
    if (!first_hit(self, a, b, skip, n_skip, &s, &face)) Py_RETURN_NONE;
    return Py_BuildValue("(dL)", s, (long long)face);
}

/* first_hit over many segments at once: a and b are (N, 3) float64 buffers; the result is N
 * float64s (as bytes): s of the first entry of a[i] -> b[i], or NaN where it enters nothing.
 * The casts run without the GIL (they read the kernel's arrays only). */
static PyObject *Kernel_first_hits(Kernel *self, PyObject *const *args, Py_ssize_t nargs) {
    if (not_set_up(self)) return NULL;
    if (nargs != 2) return PyErr_Format(PyExc_TypeError, "first_hits(a, b) takes 2 arrays");
    Py_buffer va, vb;
    if (PyObject_GetBuffer(args[0], &va, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    if (PyObject_GetBuffer(args[1], &vb, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyBuffer_Release(&va);
        return NULL;
    }
    PyObject *out = NULL;
    int doubles = va.itemsize == 8 && vb.itemsize == 8 && va.format && vb.format &&
                  va.format[0] == 'd' && vb.format[0] == 'd';
    if (!doubles || va.len != vb.len || va.len % 24 != 0) {
        PyErr_SetString(PyExc_ValueError, "first_hits needs two (N, 3) float64 arrays");
    } else {
        Py_ssize_t n = va.len / 24;
        out = PyBytes_FromStringAndSize(NULL, n * 8);
        if (out) {
            double *s = (double *)PyBytes_AS_STRING(out);
            const double *pa = (const double *)va.buf, *pb = (const double *)vb.buf;
            Py_BEGIN_ALLOW_THREADS
            for (Py_ssize_t i = 0; i < n; i++) {
                V3 a = {pa[3 * i], pa[3 * i + 1], pa[3 * i + 2]};
                V3 b = {pb[3 * i], pb[3 * i + 1], pb[3 * i + 2]};
                double t;
                int64_t face;
                s[i] = first_hit(self, a, b, NULL, 0, &t, &face) ? t : NAN;
            }
            Py_END_ALLOW_THREADS
        }
    }
    PyBuffer_Release(&va);
    PyBuffer_Release(&vb);
    return out;
}

static PyMethodDef Kernel_methods[] = {
    {"constrain", (PyCFunction)(void (*)(void))Kernel_constrain, METH_FASTCALL,
     "constrain(proxy, x) -> (goal, faces): one tick of the proxy towards x (m)."},
    {"first_hit", (PyCFunction)(void (*)(void))Kernel_first_hit, METH_FASTCALL,
     "first_hit(a, b, skip=()) -> (s, face) or None: first entry of a -> b into the surface."},
    {"first_hits", (PyCFunction)(void (*)(void))Kernel_first_hits, METH_FASTCALL,
     "first_hits(a, b) -> bytes of N float64: first_hit's s for each a[i] -> b[i], NaN if none."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject KernelType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "tchi_web.haptics._proxy.Kernel",
    .tp_doc = "A mesh's arrays held for compiled proxy ticks (built by MeshIndex).",
    .tp_basicsize = sizeof(Kernel),
    .tp_itemsize = 0,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Kernel_init,
    .tp_dealloc = (destructor)Kernel_dealloc,
    .tp_methods = Kernel_methods,
};

/* ------------------------------------------------------- the C interface (_proxy_api.h) */

static void api_constrain(PyObject *kernel, const double p[3], const double x[3], double goal[3],
                          int64_t faces[4], int *n_faces) {
    V3 g = constrain((const Kernel *)kernel, (V3){p[0], p[1], p[2]}, (V3){x[0], x[1], x[2]},
                     faces, n_faces);
    goal[0] = g.x;
    goal[1] = g.y;
    goal[2] = g.z;
}

static void api_arrays(PyObject *kernel, const double **face_data, const int64_t **faces,
                       Py_ssize_t *n_faces) {
    const Kernel *k = (const Kernel *)kernel;
    *face_data = k->fd;
    *faces = k->f;
    *n_faces = k->nf;
}

static TchiProxyAPI proxy_api = {TCHI_PROXY_API_VERSION, &KernelType, api_constrain, api_arrays};

static struct PyModuleDef proxy_module = {
    .m_base = PyModuleDef_HEAD_INIT,
    .m_name = "_proxy",
    .m_doc = "The god-object's compiled hot path (see render.py).",
    .m_size = -1,
};

PyMODINIT_FUNC PyInit__proxy(void) {
    if (PyType_Ready(&KernelType) < 0) return NULL;
    PyObject *m = PyModule_Create(&proxy_module);
    if (!m) return NULL;
    Py_INCREF(&KernelType);
    if (PyModule_AddObject(m, "Kernel", (PyObject *)&KernelType) < 0) {
        Py_DECREF(&KernelType);
        Py_DECREF(m);
        return NULL;
    }
    PyObject *capsule = PyCapsule_New(&proxy_api, "tchi_web.haptics._proxy._C_API", NULL);
    if (!capsule || PyModule_AddObject(m, "_C_API", capsule) < 0) {
        Py_XDECREF(capsule);
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
