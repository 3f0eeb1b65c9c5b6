/* A plain C99 sequential pour of equal hard spheres under athermal (or thermal) gravity: the
 * yardstick that experiments/bench_vs_c.py runs beside hsjax.
 *
 * The move and acceptance rule are hsjax's (hsjax/metropolis.py, reference_sweep):
 *
 *   one pass = every sphere once, in a fresh uniform random permutation (Fisher-Yates);
 *   trial r' = r + delta * xi, xi uniform in the open cube (-1, 1)^3;
 *   periodic x, y wrap: x' - L floor(x' / L);
 *   reject if the trial leaves the floor (z' < d/2), a side wall on a non-periodic axis
 *   (x' < d/2 or x' > L - d/2) or the ceiling (z' > ceiling - d/2); touching is allowed;
 *   gravity: dU = (m/m_ref) g dz / d_ref = dz / d here (g = 1, equal masses);
 *     athermal (T* = 0): reject every uphill move (dU > 0) before looking at any neighbour;
 *     thermal (T* > 0): an uphill move survives only if dU < -T* log(u), u uniform in (0, 1);
 *   then reject if any other centre is strictly closer than d (minimum image in x, y); the
 *   search stops at the first overlapping neighbour.
 *
 * Neighbours are found through a cell list (cells >= d on every axis, 27-cell stencil), kept up
 * to date as accepted moves carry spheres from cell to cell. Each cell stores its members'
 * coordinates contiguously, so the overlap test reads a few short contiguous runs. Double
 * precision throughout. Random numbers: xoshiro256** seeded by splitmix64.
 *
 * Bit-for-bit with reference_sweep. With --replay FILE the visiting order, the displacements and
 * log(u) are read from FILE instead of drawn, and the program computes exactly what
 * reference_sweep computes on the same inputs, in the same float64 operations: the same wrap
 * formula, the same bounds, dr = r_j - r' and r2 = (dx dx + dy dy) + dz dz against d d. The
 * minimum image is dx - L * k with k in {-1, 0, 1}, which equals NumPy's dx - L round(dx / L)
 * (both coordinates lie in [0, L], so |dx| <= L) except where |dx| is within rounding of L / 2;
 * there both give |dx| >= L / 2 >= 1.5 d (periodic sides must be >= 3 d), far from any overlap.
 * Build with floating-point contraction off (-ffp-contract=off; the default of -std=c99 on gcc):
 * a fused multiply-add would round differently from NumPy.
 *
 * Usage (every length in the same unit):
 *   pour --in START --out FINAL --n N --diameter D --box LX LY H --max-move DELTA
 *        --passes P --seed S [--temperature T] [--walls-x] [--walls-y] [--ceiling Z]
 *        [--replay FILE] [--cell-capacity K] [--split K]
 * START and FINAL are raw little-endian float64 arrays of shape (N, 3), C order, z vertical.
 * A replay FILE holds, for each of the P passes: N int64 visiting order, N x 3 float64
 * displacements (already times delta; the t-th row moves the t-th visited sphere), N float64
 * log(u) (read and ignored when T* = 0).
 * Prints one JSON line: wall_s (clock_gettime around the pass loop only), trial_moves,
 * trial_moves_per_s, accepted (and accepted_per_pass with --replay); with --split K also
 * split_wall_s and split_trial_moves_per_s, the wall time and rate of passes [0, K) and [K, P)
 * (to compare a window of the pour with another code's).
 * Exit status: 0 done, 2 bad input (one line on stderr naming the parameter), 1 I/O failure.
 */
#define _POSIX_C_SOURCE 199309L

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

/* ------------------------------------------------------------------ random numbers */
typedef struct {
    uint64_t s[4];
} rng_t;

static uint64_t splitmix64(uint64_t *x) {
    uint64_t z = (*x += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}

static void rng_seed(rng_t *r, uint64_t seed) {
    int k;
    for (k = 0; k < 4; k++) r->s[k] = splitmix64(&seed);
}

static uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }

/* xoshiro256** (Blackman and Vigna) */
static uint64_t rng_next(rng_t *r) {
    uint64_t *s = r->s;
    const uint64_t result = rotl(s[1] * 5, 7) * 9;
    const uint64_t t = s[1] << 17;
    s[2] ^= s[0];
    s[3] ^= s[1];
    s[1] ^= s[2];
    s[0] ^= s[3];
    s[2] ^= t;
    s[3] = rotl(s[3], 45);
    return result;
}

/* Uniform in the open interval (-1, 1): (k + 1/2) 2^-51 - 1 with k a 52-bit integer; exact,
 * never +-1. */
static double uniform_symmetric(rng_t *r) {
    return ((double)(rng_next(r) >> 12) + 0.5) * 0x1p-51 - 1.0;
}

/* Uniform in the open interval (0, 1): (k + 1/2) 2^-52; never 0, so log is finite. */
static double uniform_open(rng_t *r) { return ((double)(rng_next(r) >> 12) + 0.5) * 0x1p-52; }

/* Uniform integer in [0, range), unbiased (Lemire's multiply-and-reject). */
static uint32_t uniform_below(rng_t *r, uint32_t range) {
    uint64_t m = (uint64_t)(uint32_t)(rng_next(r) >> 32) * range;
    uint32_t low = (uint32_t)m;
    if (low < range) {
        uint32_t threshold = (uint32_t)(-range) % range;
        while (low < threshold) {
            m = (uint64_t)(uint32_t)(rng_next(r) >> 32) * range;
            low = (uint32_t)m;
        }
    }
    return (uint32_t)(m >> 32);
}

/* ------------------------------------------------------------------ the system */
typedef struct {
    int n;
    double d, radius, contact2;
    double box[3];
    int periodic[2];      /* x, y */
    double half_side[2];  /* L / 2 on periodic axes */
    double low[3], high[3];
    int has_ceiling;
    double ceiling;
    double delta, temperature, weight; /* weight: dU per unit dz, 1 / d */
} system_t;

/* Cells of side >= d (times a 1e-9 margin, so that rounding in the cell index can never put
 * two spheres closer than d two cells apart). A coordinate beyond the grid on a non-periodic
 * axis is clamped into the edge cell, which keeps every pair closer than d in adjacent cells. */
typedef struct {
    int count[3];
    double inverse_width[3];
    int num_cells, capacity;
    int *members;                /* (num_cells, capacity) sphere ids */
    double *cx, *cy, *cz;        /* (num_cells, capacity) their coordinates */
    int *size;                   /* (num_cells,) */
    int *cell_of, *slot_of;      /* (n,) */
    int *stencil, *stencil_size; /* (num_cells, 27) distinct neighbour cells, self included */
} cells_t;

static void fail(const char *message) {
    fprintf(stderr, "pour: %s\n", message);
    exit(2);
}

static void *checked_calloc(size_t count, size_t size) {
    void *p = calloc(count ? count : 1, size);
    if (!p) {
        fprintf(stderr, "pour: out of memory (%zu x %zu bytes)\n", count, size);
        exit(1);
    }
    return p;
}

static int axis_cell(const cells_t *c, int axis, double v) {
    double f = floor(v * c->inverse_width[axis]);
    if (f < 0.0) f = 0.0;
    if (f > c->count[axis] - 1) f = c->count[axis] - 1;
    return (int)f;
}

static int cell_index(const cells_t *c, double x, double y, double z) {
    return (axis_cell(c, 0, x) * c->count[1] + axis_cell(c, 1, y)) * c->count[2] + axis_cell(c, 2, z);
}

static int axis_neighbours(int cell, int count, int periodic, int *out) {
    int k, m = 0, off;
    if (periodic && count < 3) {
        for (k = 0; k < count; k++) out[m++] = k;
        return m;
    }
    for (off = -1; off <= 1; off++) {
        k = cell + off;
        if (periodic) k = (k + count) % count;
        else if (k < 0 || k >= count) continue;
        out[m++] = k;
    }
    return m;
}

static void cells_allocate(cells_t *c, int n, int capacity) {
    size_t slots = (size_t)c->num_cells * (size_t)capacity;
    c->capacity = capacity;
    c->members = checked_calloc(slots, sizeof(int));
    c->cx = checked_calloc(slots, sizeof(double));
    c->cy = checked_calloc(slots, sizeof(double));
    c->cz = checked_calloc(slots, sizeof(double));
    c->size = checked_calloc((size_t)c->num_cells, sizeof(int));
    c->cell_of = checked_calloc((size_t)n, sizeof(int));
    c->slot_of = checked_calloc((size_t)n, sizeof(int));
}

/* Double every cell's room, keeping each member in its slot. Rare: only a crowded edge cell
 * (a hot gas piled into the top cell layer) can fill one. */
static void cells_grow(cells_t *c) {
    const int old = c->capacity, capacity = 2 * old;
    const size_t slots = (size_t)c->num_cells * (size_t)capacity;
    int *members = checked_calloc(slots, sizeof(int));
    double *cx = checked_calloc(slots, sizeof(double)), *cy = checked_calloc(slots, sizeof(double));
    double *cz = checked_calloc(slots, sizeof(double));
    int cell;
    for (cell = 0; cell < c->num_cells; cell++) {
        size_t from = (size_t)cell * old, to = (size_t)cell * capacity, count = (size_t)c->size[cell];
        memcpy(members + to, c->members + from, count * sizeof(int));
        memcpy(cx + to, c->cx + from, count * sizeof(double));
        memcpy(cy + to, c->cy + from, count * sizeof(double));
        memcpy(cz + to, c->cz + from, count * sizeof(double));
    }
    free(c->members);
    free(c->cx);
    free(c->cy);
    free(c->cz);
    c->members = members;
    c->cx = cx;
    c->cy = cy;
    c->cz = cz;
    c->capacity = capacity;
}

static void cells_insert(cells_t *c, const double *pos, int i, int cell) {
    size_t at;
    int k;
    if (c->size[cell] == c->capacity) cells_grow(c);
    k = c->size[cell];
    at = (size_t)cell * c->capacity + k;
    c->members[at] = i;
    c->cx[at] = pos[3 * i];
    c->cy[at] = pos[3 * i + 1];
    c->cz[at] = pos[3 * i + 2];
    c->size[cell] = k + 1;
    c->cell_of[i] = cell;
    c->slot_of[i] = k;
}

static void cells_remove(cells_t *c, int i) {
    int cell = c->cell_of[i], k = c->slot_of[i], last = c->size[cell] - 1;
    size_t base = (size_t)cell * c->capacity;
    if (k != last) {
        int moved = c->members[base + last];
        c->members[base + k] = moved;
        c->cx[base + k] = c->cx[base + last];
        c->cy[base + k] = c->cy[base + last];
        c->cz[base + k] = c->cz[base + last];
        c->slot_of[moved] = k;
    }
    c->size[cell] = last;
}

static void cells_build(cells_t *c, const system_t *s, const double *pos, int capacity) {
    double extent[3], top = 0.0, margin = s->d * (1.0 + 1e-9);
    int axis, i, a, b, e;
    for (i = 0; i < s->n; i++)
        if (pos[3 * i + 2] > top) top = pos[3 * i + 2];
    extent[0] = s->box[0];
    extent[1] = s->box[1];
    extent[2] = s->has_ceiling ? s->ceiling : (top > s->box[2] ? top : s->box[2]) + s->d;
    for (axis = 0; axis < 3; axis++) {
        double count = floor(extent[axis] / margin);
        if (count < 1.0) count = 1.0;
        if (count > 4096.0) count = 4096.0;
        c->count[axis] = (int)count;
        /* width = extent / count >= margin, so 1 / width <= 1 / margin */
        c->inverse_width[axis] = c->count[axis] / extent[axis];
    }
    c->num_cells = c->count[0] * c->count[1] * c->count[2];
    cells_allocate(c, s->n, capacity);
    c->stencil = checked_calloc((size_t)c->num_cells * 27, sizeof(int));
    c->stencil_size = checked_calloc((size_t)c->num_cells, sizeof(int));
    for (a = 0; a < c->count[0]; a++)
        for (b = 0; b < c->count[1]; b++)
            for (e = 0; e < c->count[2]; e++) {
                int nx[3], ny[3], nz[3], mx, my, mz, p, q, r, cell = (a * c->count[1] + b) * c->count[2] + e;
                int *out = c->stencil + 27 * (size_t)cell, m = 0;
                mx = axis_neighbours(a, c->count[0], s->periodic[0], nx);
                my = axis_neighbours(b, c->count[1], s->periodic[1], ny);
                mz = axis_neighbours(e, c->count[2], 0, nz);
                for (p = 0; p < mx; p++)
                    for (q = 0; q < my; q++)
                        for (r = 0; r < mz; r++) out[m++] = (nx[p] * c->count[1] + ny[q]) * c->count[2] + nz[r];
                c->stencil_size[cell] = m;
            }
    for (i = 0; i < s->n; i++)
        cells_insert(c, pos, i, cell_index(c, pos[3 * i], pos[3 * i + 1], pos[3 * i + 2]));
}

/* Does a trial centre (tx, ty, tz) of sphere i come strictly closer than d to another centre? */
static int overlaps(const cells_t *c, const system_t *s, int i, int cell, double tx, double ty, double tz) {
    const int *stencil = c->stencil + 27 * (size_t)cell;
    const int ns = c->stencil_size[cell];
    const double lx = s->box[0], ly = s->box[1], hx = s->half_side[0], hy = s->half_side[1];
    const int px = s->periodic[0], py = s->periodic[1];
    int q, k;
    for (q = 0; q < ns; q++) {
        const int other = stencil[q], m = c->size[other];
        const size_t base = (size_t)other * c->capacity;
        const double *x = c->cx + base, *y = c->cy + base, *z = c->cz + base;
        const int *id = c->members + base;
        for (k = 0; k < m; k++) {
            double dx = x[k] - tx, dy = y[k] - ty, dz = z[k] - tz, r2;
            if (px) dx -= lx * (double)((dx > hx) - (dx < -hx));
            if (py) dy -= ly * (double)((dy > hy) - (dy < -hy));
            r2 = dx * dx + dy * dy + dz * dz;
            if (r2 < s->contact2 && id[k] != i) return 1;
        }
    }
    return 0;
}

/* One trial of sphere i by displacement (ux, uy, uz); log_u is used only when T* > 0. */
static int trial(cells_t *c, const system_t *s, double *pos, int i, double ux, double uy, double uz,
                 double log_u) {
    double *p = pos + 3 * (size_t)i;
    double tx = p[0] + ux, ty = p[1] + uy, tz = p[2] + uz, dz;
    int cell;
    if (s->periodic[0]) tx = tx - s->box[0] * floor(tx / s->box[0]);
    if (s->periodic[1]) ty = ty - s->box[1] * floor(ty / s->box[1]);
    if (tz < s->low[2] || tz > s->high[2]) return 0;
    if (tx < s->low[0] || tx > s->high[0] || ty < s->low[1] || ty > s->high[1]) return 0;
    dz = tz - p[2];
    if (dz > 0.0) {
        double d_energy = s->weight * dz;
        if (s->temperature == 0.0 || !(d_energy < -s->temperature * log_u)) return 0;
    }
    cell = cell_index(c, tx, ty, tz);
    if (overlaps(c, s, i, cell, tx, ty, tz)) return 0;
    p[0] = tx;
    p[1] = ty;
    p[2] = tz;
    if (cell != c->cell_of[i]) {
        cells_remove(c, i);
        cells_insert(c, pos, i, cell);
    } else {
        size_t at = (size_t)cell * c->capacity + c->slot_of[i];
        c->cx[at] = tx;
        c->cy[at] = ty;
        c->cz[at] = tz;
    }
    return 1;
}

/* ------------------------------------------------------------------ input */
static double parse_number(const char *flag, const char *text) {
    char *end;
    double v = strtod(text, &end);
    char message[256];
    if (*text == '\0' || *end != '\0' || !isfinite(v)) {
        snprintf(message, sizeof message, "%s: expected a finite number, got '%s'", flag, text);
        fail(message);
    }
    return v;
}

static long long parse_integer(const char *flag, const char *text, long long low) {
    char *end;
    long long v = strtoll(text, &end, 10);
    char message[256];
    if (*text == '\0' || *end != '\0' || v < low) {
        snprintf(message, sizeof message, "%s: expected an integer >= %lld, got '%s'", flag, low, text);
        fail(message);
    }
    return v;
}

static void read_exact(FILE *f, void *buffer, size_t size, size_t count, const char *what) {
    if (fread(buffer, size, count, f) != count) {
        fprintf(stderr, "pour: %s: file ended early (expected %zu items of %zu bytes)\n", what, count, size);
        exit(2);
    }
}

int main(int argc, char **argv) {
    const char *in_path = NULL, *out_path = NULL, *replay_path = NULL;
    system_t s;
    cells_t cells;
    /* At most 11 centres at least d apart fit in a cell of side d to 2 d (the densest packing of
     * the spheres' bounding cube), so 16 slots per cell rarely grow; --cell-capacity 1 forces
     * the growth path (tests). */
    long long n = -1, passes = -1, seed = 0, capacity = 16, split = -1, pass, accepted = 0, *accepted_per_pass = NULL;
    double *pos, *disp = NULL, *log_u = NULL;
    int64_t *order64 = NULL;
    int *order, i, a, walls[2] = {0, 0}, have[4] = {0, 0, 0, 0};
    char message[256];
    FILE *f, *replay = NULL;
    rng_t rng;
    struct timespec t0, t1, ts;
    double wall, wall_split = 0.0;

    memset(&s, 0, sizeof s);
    memset(&cells, 0, sizeof cells);
    for (a = 1; a < argc; a++) {
        const char *flag = argv[a];
#define VALUE() (a + 1 < argc ? argv[++a] : (fail("a flag is missing its value (see the usage in pour.c)"), ""))
        if (!strcmp(flag, "--in")) in_path = VALUE();
        else if (!strcmp(flag, "--out")) out_path = VALUE();
        else if (!strcmp(flag, "--replay")) replay_path = VALUE();
        else if (!strcmp(flag, "--n")) n = parse_integer(flag, VALUE(), 1), have[0] = 1;
        else if (!strcmp(flag, "--diameter")) s.d = parse_number(flag, VALUE()), have[1] = 1;
        else if (!strcmp(flag, "--box")) {
            int k;
            for (k = 0; k < 3; k++) s.box[k] = parse_number(flag, VALUE());
            have[2] = 1;
        } else if (!strcmp(flag, "--max-move")) s.delta = parse_number(flag, VALUE()), have[3] = 1;
        else if (!strcmp(flag, "--passes")) passes = parse_integer(flag, VALUE(), 0);
        else if (!strcmp(flag, "--seed")) seed = parse_integer(flag, VALUE(), 0);
        else if (!strcmp(flag, "--temperature")) s.temperature = parse_number(flag, VALUE());
        else if (!strcmp(flag, "--ceiling")) s.ceiling = parse_number(flag, VALUE()), s.has_ceiling = 1;
        else if (!strcmp(flag, "--cell-capacity")) capacity = parse_integer(flag, VALUE(), 1);
        else if (!strcmp(flag, "--split")) split = parse_integer(flag, VALUE(), 0);
        else if (!strcmp(flag, "--walls-x")) walls[0] = 1;
        else if (!strcmp(flag, "--walls-y")) walls[1] = 1;
        else {
            snprintf(message, sizeof message, "unknown flag '%s' (see the usage in pour.c)", flag);
            fail(message);
        }
#undef VALUE
    }
    if (!in_path || !out_path) fail("--in and --out: both are required");
    if (!have[0] || !have[1] || !have[2] || !have[3] || passes < 0)
        fail("--n, --diameter, --box, --max-move and --passes: all are required");
    if (n > 0x7fffffffLL) fail("--n: must be <= 2^31 - 1");
    if (capacity > 0x10000LL) fail("--cell-capacity: must be <= 65536");
    if (split > passes) fail("--split: must be <= --passes");
    if (!(s.d > 0.0)) fail("--diameter: must be > 0");
    if (!(s.delta > 0.0 && s.delta <= 0.5 * s.d)) fail("--max-move: must be in (0, diameter / 2]");
    if (!(s.temperature >= 0.0)) fail("--temperature: must be >= 0");
    for (a = 0; a < 3; a++)
        if (!(s.box[a] > 0.0)) fail("--box: every length must be > 0");
    if (s.has_ceiling && !(s.ceiling >= s.d)) fail("--ceiling: must be >= diameter");
    s.n = (int)n;
    s.radius = 0.5 * s.d;
    /* hsjax.rules.CONTACT_MARGIN["float64"]: a pair closer than (1 + 2^-45) d counts as touching */
    s.contact2 = s.d * s.d * (1.0 + 0x1p-44);
    s.weight = 1.0 / s.d;
    for (a = 0; a < 2; a++) {
        s.periodic[a] = !walls[a];
        s.half_side[a] = 0.5 * s.box[a];
        if (s.periodic[a] && s.box[a] < 3.0 * s.d) {
            snprintf(message, sizeof message, "--box: a periodic side must be >= 3 diameters, got %g", s.box[a]);
            fail(message);
        }
        s.low[a] = s.periodic[a] ? -INFINITY : s.radius;
        s.high[a] = s.periodic[a] ? INFINITY : s.box[a] - s.radius;
    }
    s.low[2] = s.radius;
    s.high[2] = s.has_ceiling ? s.ceiling - s.radius : INFINITY;

    pos = checked_calloc((size_t)s.n * 3, sizeof(double));
    f = fopen(in_path, "rb");
    if (!f) {
        fprintf(stderr, "pour: --in: cannot open '%s'\n", in_path);
        return 1;
    }
    read_exact(f, pos, sizeof(double), (size_t)s.n * 3, "--in");
    fclose(f);
    for (i = 0; i < s.n; i++)
        for (a = 0; a < 3; a++) {
            double v = pos[3 * i + a];
            int outside = !isfinite(v) || (a < 2 && s.periodic[a] ? (v < 0.0 || v > s.box[a]) : (v < s.low[a] || v > s.high[a]));
            if (outside) {
                snprintf(message, sizeof message, "--in: sphere %d coordinate %d = %g lies outside its allowed range", i, a, v);
                fail(message);
            }
        }
    cells_build(&cells, &s, pos, (int)capacity);

    order = checked_calloc((size_t)s.n, sizeof(int));
    for (i = 0; i < s.n; i++) order[i] = i;
    rng_seed(&rng, (uint64_t)seed);
    if (replay_path) {
        replay = fopen(replay_path, "rb");
        if (!replay) {
            fprintf(stderr, "pour: --replay: cannot open '%s'\n", replay_path);
            return 1;
        }
        order64 = checked_calloc((size_t)s.n, sizeof(int64_t));
        disp = checked_calloc((size_t)s.n * 3, sizeof(double));
        log_u = checked_calloc((size_t)s.n, sizeof(double));
        accepted_per_pass = checked_calloc((size_t)passes, sizeof(long long));
    }

    clock_gettime(CLOCK_MONOTONIC, &t0);
    ts = t0;
    for (pass = 0; pass < passes; pass++) {
        long long before = accepted;
        if (pass == split) clock_gettime(CLOCK_MONOTONIC, &ts);
        if (replay) {
            read_exact(replay, order64, sizeof(int64_t), (size_t)s.n, "--replay");
            read_exact(replay, disp, sizeof(double), (size_t)s.n * 3, "--replay");
            read_exact(replay, log_u, sizeof(double), (size_t)s.n, "--replay");
            for (i = 0; i < s.n; i++) {
                if (order64[i] < 0 || order64[i] >= s.n) fail("--replay: a visiting order entry is not a sphere index");
                accepted += trial(&cells, &s, pos, (int)order64[i], disp[3 * i], disp[3 * i + 1], disp[3 * i + 2],
                                  log_u[i]);
            }
            accepted_per_pass[pass] = accepted - before;
            continue;
        }
        for (i = s.n - 1; i > 0; i--) { /* Fisher-Yates */
            int j = (int)uniform_below(&rng, (uint32_t)i + 1u), t = order[i];
            order[i] = order[j];
            order[j] = t;
        }
        for (i = 0; i < s.n; i++) {
            double ux = s.delta * uniform_symmetric(&rng);
            double uy = s.delta * uniform_symmetric(&rng);
            double uz = s.delta * uniform_symmetric(&rng);
            /* log(u) only where it can matter: an uphill move at T* > 0 */
            double lu = (s.temperature > 0.0 && uz > 0.0) ? log(uniform_open(&rng)) : 0.0;
            accepted += trial(&cells, &s, pos, order[i], ux, uy, uz, lu);
        }
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    if (split == passes) ts = t1;
    wall = (double)(t1.tv_sec - t0.tv_sec) + 1e-9 * (double)(t1.tv_nsec - t0.tv_nsec);
    wall_split = (double)(ts.tv_sec - t0.tv_sec) + 1e-9 * (double)(ts.tv_nsec - t0.tv_nsec);

    f = fopen(out_path, "wb");
    if (!f || fwrite(pos, sizeof(double), (size_t)s.n * 3, f) != (size_t)s.n * 3 || fclose(f) != 0) {
        fprintf(stderr, "pour: --out: cannot write '%s'\n", out_path);
        return 1;
    }
    printf("{\"wall_s\": %.9g, \"trial_moves\": %lld, \"trial_moves_per_s\": %.9g, \"accepted\": %lld, "
           "\"passes\": %lld, \"n\": %d, \"cells\": [%d, %d, %d]",
           wall, (long long)s.n * passes, wall > 0 ? (double)s.n * (double)passes / wall : 0.0, accepted, passes,
           s.n, cells.count[0], cells.count[1], cells.count[2]);
    if (split >= 0) {
        double first = wall_split, second = wall - wall_split;
        printf(", \"split\": %lld, \"split_wall_s\": [%.9g, %.9g], \"split_trial_moves_per_s\": [%.9g, %.9g]", split,
               first, second, first > 0 ? (double)s.n * (double)split / first : 0.0,
               second > 0 ? (double)s.n * (double)(passes - split) / second : 0.0);
    }
    if (replay) {
        printf(", \"accepted_per_pass\": [");
        for (pass = 0; pass < passes; pass++) printf("%s%lld", pass ? ", " : "", accepted_per_pass[pass]);
        printf("]");
    }
    printf("}\n");
    return 0;
}
