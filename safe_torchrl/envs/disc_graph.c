/*
 * Native CPU kernel of safe_torchrl.envs.disc_graph.shortest_way, float32.
 *
 * The torch implementation in disc_graph.py builds every blocked drone's graph as [B, M, M]
 * tensors (M = 2 + K·s nodes) and relaxes it by Bellman–Ford over the whole batch; here each
 * drone's graph is built and searched on its own, in a workspace of M² floats. It is
 * the same method, written to give the same bits: every value is computed with the operations
 * torch applies to it, in float32 and in the same order, so that the route, an observation a
 * policy was trained on, does not depend on which implementation computed it:
 *
 *   - a 2-vector's norm is sqrtf(fmaf(y, y, x·x)), as torch's CPU norm reduction computes it;
 *   - a sum of two products is (a·b) + (c·d), rounded after each operation (no contraction:
 *     ISO C mode, no -ffast-math);
 *   - the Python scalars of disc_graph.py (cos π/s, KEEP, …) arrive rounded to float32, as
 *     torch rounds a scalar operand of a float32 tensor;
 *   - Bellman–Ford's fixed point is found by Dijkstra from t instead. Both compute, for every
 *     node, the least over paths to t of the path's cost fl(w₁ + fl(w₂ + …)): with w ≥ 0,
 *     fl(w + x) ≥ x and is monotone in x, which is all either method needs (Knuth's
 *     generalisation of Dijkstra to superior functions);
 *   - argmin takes the first least index, as torch's does.
 *
 * The tests compare the two implementations bit for bit on random scenes.
 *
 * Memory: one heap workspace per thread and call (nodes, masks and the M × M weights).
 */
#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>

#define DG_MAX_THREADS 64
#define DG_MIN_PER_THREAD 64 /* a blocked drone takes ~10 µs: 64 of them outweigh a thread's start */

typedef struct {
    int64_t e;          /* drones */
    int k, sides;       /* discs per drone, polygon sides */
    const float *p, *t, *c, *r, *corner; /* [E,2], [E,2], [E,K,2], [E,K], [s,2] */
    float cos_s, slack_s, keep, tiny, tiny_sq, on_node, eps_len; /* torch's float32 scalars */
    float *dir;         /* [E,2] */
    uint8_t *found;     /* [E] */
} dg_args;

static float dg_norm(float x, float y) { return sqrtf(fmaf(y, y, x * x)); }

/* disc_graph._segment_gap for one disc: distance from (cx, cy) to a + σ·step, σ ∈ [0, 1] */
static float dg_gap(float ax, float ay, float sx, float sy, float cx, float cy, float tiny_sq)
{
    float num = (cx - ax) * sx + (cy - ay) * sy;
    float den = sx * sx + sy * sy;
    if (den < tiny_sq) /* clamp_min */
        den = tiny_sq;
    float sigma = num / den;
    if (sigma < 0.0f) /* clamp(0, 1) */
        sigma = 0.0f;
    if (sigma > 1.0f)
        sigma = 1.0f;
    float qx = ax + sigma * sx - cx, qy = ay + sigma * sy - cy;
    return dg_norm(qx, qy);
}

/* One drone. ws: 3M + M·M + K floats, then 2M + 2K bytes (M = 2 + K·s nodes, K discs). */
static void dg_one(const dg_args *A, int64_t e, float *ws)
{
    const int k = A->k, s = A->sides, m = 2 + k * s;
    const float *p = A->p + 2 * e, *t = A->t + 2 * e, *c = A->c + 2 * (int64_t)k * e, *r0 = A->r + (int64_t)k * e;
    float *dir = A->dir + 2 * e;
    float ox = t[0] - p[0], oy = t[1] - p[1];
    float on = dg_norm(ox, oy);
    if (on < A->tiny)
        on = A->tiny;
    dir[0] = ox / on;
    dir[1] = oy / on;
    A->found[e] = 1;
    if (k == 0)
        return;

    float *nx = ws, *ny = nx + m, *to_go = ny + m, *w = to_go + m, *r = w + (int64_t)m * m;
    uint8_t *kept = (uint8_t *)(r + k), *done = kept + m, *near_p = done + m, *near_t = near_p + k;
    const float cs = A->cos_s;
    int blocked = 0;
    for (int j = 0; j < k; ++j) {
        float cx = c[2 * j], cy = c[2 * j + 1];
        float to_p = dg_norm(cx - p[0], cy - p[1]), to_t = dg_norm(cx - t[0], cy - t[1]);
        float rj = r0[j], lo = to_p < to_t ? to_p : to_t; /* torch.minimum: no NaN here (finite inputs) */
        rj = rj < lo ? rj : lo;
        r[j] = rj;
        float outer = rj / cs;
        near_p[j] = to_p < outer;
        near_t[j] = to_t < outer;
        float rad = (near_p[j] || near_t[j]) ? rj * cs : rj;
        if (dg_gap(p[0], p[1], ox, oy, cx, cy, A->tiny_sq) < rad * A->keep)
            blocked = 1;
    }
    if (!blocked)
        return;

    /* nodes: p, t, then disc j's corner i at 2 + j·s + i */
    nx[0] = p[0], ny[0] = p[1], nx[1] = t[0], ny[1] = t[1];
    for (int j = 0; j < k; ++j) {
        float big = r[j] / cs;
        for (int i = 0; i < s; ++i) {
            nx[2 + j * s + i] = c[2 * j] + big * A->corner[2 * i];
            ny[2 + j * s + i] = c[2 * j + 1] + big * A->corner[2 * i + 1];
        }
    }
    for (int a = 0; a < m; ++a) { /* a vertex inside another disc is dropped */
        kept[a] = 1;
        for (int j = 0; j < k && kept[a]; ++j)
            if (!(dg_norm(nx[a] - c[2 * j], ny[a] - c[2 * j + 1]) >= r[j] * A->keep))
                kept[a] = 0;
    }
    /* w[a·m + b]: the leg from a to b where it is a candidate that sees past every disc, else inf */
    for (int a = 0; a < m; ++a) {
        float rax = a < 2 ? 0.0f : A->corner[2 * ((a - 2) % s)], ray = a < 2 ? 0.0f : A->corner[2 * ((a - 2) % s) + 1];
        for (int b = 0; b < m; ++b) {
            float *wab = w + (int64_t)a * m + b;
            *wab = INFINITY;
            if (a == b || !kept[a] || !kept[b])
                continue;
            float lx = nx[b] - nx[a], ly = ny[b] - ny[a];
            float len;
            if (a >= 2 && b >= 2) { /* both ends corners: the leg must support both polygons */
                float rbx = A->corner[2 * ((b - 2) % s)], rby = A->corner[2 * ((b - 2) % s) + 1];
                float da = fabsf(lx * rax + ly * ray), db = fabsf(lx * rbx + ly * rby);
                /* most legs miss by far: (len·ss + ε)² < 1.001·len²·ss² + 1001·ε² rejects them without the
                 * square root (the 1e-4 more covers the float32 roundings of the exact test below) */
                double d = da > db ? da : db, len2 = (double)lx * lx + (double)ly * ly, ss = A->slack_s;
                if (d * d > 1.0001 * (1.001 * len2 * ss * ss + 1001.0 * (double)A->eps_len * A->eps_len))
                    continue;
                len = dg_norm(lx, ly);
                float slack = len * A->slack_s + A->eps_len;
                if (!(da <= slack) || !(db <= slack))
                    continue;
            } else {
                len = dg_norm(lx, ly);
            }
            const int at_p = a == 0 || b == 0, at_t = a == 1 || b == 1;
            int seen = 1;
            for (int j = 0; j < k && seen; ++j) {
                float rad = r[j]; /* the inscribed radius for the legs at an end its polygon holds */
                if (at_p && near_p[j])
                    rad = fminf(rad, rad * cs);
                if (at_t && near_t[j])
                    rad = fminf(rad, rad * cs);
                if (!(dg_gap(nx[a], ny[a], lx, ly, c[2 * j], c[2 * j + 1], A->tiny_sq) >= rad * A->keep))
                    seen = 0;
            }
            if (seen)
                *wab = len;
        }
    }
    /* Dijkstra towards t on the dense graph: to_go[a] = min over b of fl(w[a, b] + to_go[b]) */
    for (int a = 0; a < m; ++a)
        to_go[a] = INFINITY, done[a] = 0;
    to_go[1] = 0.0f;
    for (;;) {
        int u = -1;
        float best = INFINITY;
        for (int a = 0; a < m; ++a)
            if (!done[a] && to_go[a] < best)
                best = to_go[a], u = a;
        if (u < 0)
            break;
        done[u] = 1;
        for (int a = 0; a < m; ++a) {
            float via = w[(int64_t)a * m + u] + best;
            if (!done[a] && via < to_go[a])
                to_go[a] = via;
        }
    }
    /* the first node of the way from p: not p itself, nor a node p already stands on */
    int first = 0;
    float least = INFINITY;
    for (int b = 0; b < m; ++b) {
        float lx = nx[b] - nx[0], ly = ny[b] - ny[0];
        float via = w[b] + to_go[b];
        if (dg_norm(lx, ly) < A->on_node)
            via = INFINITY;
        if (via < least)
            least = via, first = b;
    }
    if (!(least < INFINITY)) {
        A->found[e] = 0;
        return;
    }
    float hx = nx[first] - p[0], hy = ny[first] - p[1];
    float hn = dg_norm(hx, hy);
    if (hn < A->tiny)
        hn = A->tiny;
    dir[0] = hx / hn;
    dir[1] = hy / hn;
}

typedef struct {
    const dg_args *A;
    int64_t e0, e1;
    int rc;
} dg_job;

static void *dg_run(void *arg)
{
    dg_job *j = (dg_job *)arg;
    const int m = 2 + j->A->k * j->A->sides, k = j->A->k;
    size_t bytes = sizeof(float) * ((size_t)3 * m + (size_t)m * m + k) + (size_t)2 * m + (size_t)2 * k;
    float *ws = (float *)malloc(bytes);
    if (!ws) {
        j->rc = 4;
        return NULL;
    }
    for (int64_t e = j->e0; e < j->e1; ++e)
        dg_one(j->A, e, ws);
    free(ws);
    j->rc = 0;
    return NULL;
}

/*
 * shortest_way for E drones, float32, row-major contiguous inputs (disc_graph.py's module
 * docstring has the method; its Python caller checks shapes and finiteness). Writes dir [E, 2]
 * and found [E] (0/1 bytes). Scalars: cos π/s, sin π/s + SUPPORT_EPS, KEEP, TINY, TINY_SQ, ON_NODE,
 * LEG_EPS (disc_graph.py's tolerances), each rounded to float32 by the caller. Returns 0, or 4 when a workspace cannot be allocated.
 */
int dg_shortest_way(int64_t e, int k, int sides, const float *p, const float *t, const float *c, const float *r,
                    const float *corner, float cos_s, float slack_s, float keep, float tiny, float tiny_sq,
                    float on_node, float eps_len, float *dir, uint8_t *found, int threads)
{
    dg_args A = {e, k, sides, p, t, c, r, corner, cos_s, slack_s, keep, tiny, tiny_sq, on_node, eps_len, dir, found};
    if (threads > DG_MAX_THREADS)
        threads = DG_MAX_THREADS;
    if ((int64_t)threads * DG_MIN_PER_THREAD > e)
        threads = (int)(e / DG_MIN_PER_THREAD);
    if (threads < 2)
        threads = 1;
    dg_job jobs[DG_MAX_THREADS];
    pthread_t tid[DG_MAX_THREADS];
    int started[DG_MAX_THREADS] = {0};
    for (int i = 0; i < threads; ++i) {
        jobs[i] = (dg_job){&A, e * i / threads, e * (i + 1) / threads, 0};
        started[i] = i > 0 && pthread_create(&tid[i], NULL, dg_run, &jobs[i]) == 0;
    }
    dg_run(&jobs[0]);
    for (int i = 1; i < threads; ++i) {
        if (started[i])
            pthread_join(tid[i], NULL);
        else
            dg_run(&jobs[i]);
    }
    for (int i = 0; i < threads; ++i)
        if (jobs[i].rc)
            return jobs[i].rc;
    return 0;
}
