/*
 * The value rules of a flat inbox (rd2oc_swarm/coverage/inbox.py), checked in one pass.
 *
 * Plain C99, loaded from Python with ctypes (inbox.py, _check_fast). It is built as a
 * CPython extension module only so that setuptools compiles and installs it next to the
 * package; PyInit__inbox_check at the end creates an empty module.
 *
 * The Python side has already checked the structure (keys, dtypes, shapes, lengths) and
 * gives every array as int64 (val as float64). This function only answers whether every
 * value rule holds, and fills the two segment tables the Inbox keeps; the numpy rules in
 * inbox.py stay the reference and name what is wrong when this answers "no". A property test
 * (tests/coverage/test_inbox.py) checks that both give the same verdict.
 *
 * Rules (m senders, H held pairs, P parts, E entries, n samples):
 *   senders[0]: agent ids in [0, max_id], strictly increasing;
 *   senders[1], senders[2]: counts >= 0 adding up to H and P (segments of held and parts);
 *   held: per sender, agent ids in [0, max_id] strictly increasing, versions in [0, max_version];
 *   parts: per sender, agent ids in [0, max_id] strictly increasing; version, since, complete
 *          in [0, max_version]; complete <= version; entry counts in [0, n] adding up to E;
 *   idx: per part, in [0, n) strictly increasing;  val: finite, >= 0;
 *   stamp: in (since, version] of its part.
 */
#include <Python.h>
#include <math.h>
#include <stdint.h>

/* Start offsets of the segments of counts[0..k) (each >= 0, summing to total) into ptr[0..k]. */
static int segments(int64_t k, const int64_t *counts, int64_t total, int64_t *ptr) {
    int64_t at = 0;
    ptr[0] = 0;
    for (int64_t i = 0; i < k; i++) {
        int64_t c = counts[i];
        if (c < 0 || c > total - at) return 0;
        at += c;
        ptr[i + 1] = at;
    }
    return at == total;
}

/*
 * Returns 1 if every rule holds (ptrs, 2 x (m + 1), then holds the start offsets of each sender's
 * held pairs, then of its parts), else 0. senders: 3 x m, held: 2 x H, parts: 5 x P (row-major,
 * int64); idx, stamp: E int64; val: E double. An array with no element may be NULL.
 */
int64_t rd2oc_inbox_check(int64_t n, int64_t max_id, int64_t max_version,
                          int64_t m, const int64_t *senders,
                          int64_t H, const int64_t *held,
                          int64_t P, const int64_t *parts,
                          int64_t E, const int64_t *idx, const double *val, const int64_t *stamp,
                          int64_t *ptrs) {
    int64_t *held_ptr = ptrs, *part_ptr = ptrs + m + 1;
    const int64_t *ids = senders, *n_held = senders + m, *n_parts = senders + 2 * m;
    for (int64_t k = 0; k < m; k++) {
        if (ids[k] < 0 || ids[k] > max_id) return 0;
        if (k > 0 && ids[k] <= ids[k - 1]) return 0;
    }
    if (!segments(m, n_held, H, held_ptr) || !segments(m, n_parts, P, part_ptr)) return 0;

    const int64_t *h_id = held, *h_version = held + H;
    for (int64_t k = 0; k < m; k++) {
        for (int64_t j = held_ptr[k]; j < held_ptr[k + 1]; j++) {
            if (h_id[j] < 0 || h_id[j] > max_id) return 0;
            if (j > held_ptr[k] && h_id[j] <= h_id[j - 1]) return 0;
            if (h_version[j] < 0 || h_version[j] > max_version) return 0;
        }
    }

    const int64_t *q = parts, *version = parts + P, *since = parts + 2 * P, *complete = parts + 3 * P,
                  *counts = parts + 4 * P;
    int64_t at = 0;
    for (int64_t k = 0; k < m; k++) {
        for (int64_t p = part_ptr[k]; p < part_ptr[k + 1]; p++) {
            if (q[p] < 0 || q[p] > max_id) return 0;
            if (p > part_ptr[k] && q[p] <= q[p - 1]) return 0;
            if (version[p] < 0 || version[p] > max_version) return 0;
            if (since[p] < 0 || since[p] > max_version) return 0;
            if (complete[p] < 0 || complete[p] > max_version || complete[p] > version[p]) return 0;
            int64_t c = counts[p];
            if (c < 0 || c > n || c > E - at) return 0;
            for (int64_t e = at; e < at + c; e++) {
                if (idx[e] < 0 || idx[e] >= n) return 0;
                if (e > at && idx[e] <= idx[e - 1]) return 0;
                if (!isfinite(val[e]) || val[e] < 0.0) return 0;
                if (stamp[e] <= since[p] || stamp[e] > version[p]) return 0;
            }
            at += c;
        }
    }
    return at == E;
}

/* ------------------------------------------------- CPython module (empty) */
static struct PyModuleDef moddef = {
    PyModuleDef_HEAD_INIT, "_inbox_check",
    "The value rules of a flat inbox: a plain C function loaded with ctypes (see inbox.py).",
    -1, NULL,
};

PyMODINIT_FUNC PyInit__inbox_check(void) { return PyModule_Create(&moddef); }
