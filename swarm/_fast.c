/* swarm._fast: the C backend of the hot path's computations (optional; see swarm/native.py).
 *
 * Each function here has the name and the signature of a reference in Python, and computes
 * the usual case of a lockstep tick with the same results: the same values, the same float
 * bits (the same IEEE double operations in the same order, built with -ffp-contract=off so
 * that no multiply-add is fused) and the same bytes (what msgpack-python's Packer gives). For
 * anything else it calls that reference with the same arguments, so a caller never knows
 * which ran. swarm.native registers the references (fallback()) and the message classes
 * (bind()).
 *
 *   follower_input  agents.control.follower_input: a static edge, the measured flow
 *   leader_input    agents.control.leader_input: 3-vectors
 *   saturate        agents.control.saturate: a 3-vector
 *   step            world.dynamics.step: float64 arrays of one shape
 *   relative_measurements  world.sensing.relative_measurements: (N, 3) states
 *   encode          swarm.wire.codec.encode: a message of ints, floats and vectors
 *   decode          swarm.wire.codec.decode: the plain layout of a Command
 *   sense_rows      swarm.wire.codec.sense_rows: an agent's row of a plain SenseAll
 *   all_finite      swarm.vectors.all_finite: float64 arrays, lists and tuples of floats
 *   quiet_get       swarm.bus.zenoh_inbox.quiet_get: a timed get of a queue.SimpleQueue
 *
 * A 3-vector is a list or tuple of 3 floats, or a 1-D float64 buffer (a numpy array) of 3.
 * Results are lists of floats (the reference gives numpy arrays of the same values). The
 * tests (tests/test_native.py) hold every function to its reference. */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <signal.h>
#include <stdint.h>
#include <string.h>

#define SCHEMA_VERSION 1
#define ABSURD_SCALAR 1000000000000000LL /* messages.ABSURD_SCALAR (1e15) for ints */
#define MAX_MESSAGE_BYTES (8 << 20)     /* messages.MAX_MESSAGE_BYTES */

/* ---- reading msgpack: each reader returns 1 and advances, or 0 (not the plain layout) ---- */

typedef struct {
    const unsigned char *p, *end;
} cursor;

static uint64_t be(const unsigned char *p, int bytes)
{
    uint64_t v = 0;
    for (int i = 0; i < bytes; i++)
        v = (v << 8) | p[i];
    return v;
}

static int read_array(cursor *c, Py_ssize_t *len)
{
    if (c->p >= c->end)
        return 0;
    unsigned char b = c->p[0];
    if ((b & 0xf0) == 0x90) {
        *len = b & 0x0f;
        c->p += 1;
        return 1;
    }
    int bytes = b == 0xdc ? 2 : b == 0xdd ? 4 : 0;
    if (!bytes || c->end - c->p < 1 + bytes)
        return 0;
    *len = (Py_ssize_t)be(c->p + 1, bytes);
    c->p += 1 + bytes;
    return 1;
}

/* An int in any of msgpack's int encodings, within int64. */
static int read_int(cursor *c, int64_t *v)
{
    if (c->p >= c->end)
        return 0;
    unsigned char b = c->p[0];
    if (b <= 0x7f) {
        *v = b;
        c->p += 1;
        return 1;
    }
    if (b >= 0xe0) {
        *v = (int8_t)b;
        c->p += 1;
        return 1;
    }
    int bytes, is_signed;
    switch (b) {
    case 0xcc: bytes = 1; is_signed = 0; break;
    case 0xcd: bytes = 2; is_signed = 0; break;
    case 0xce: bytes = 4; is_signed = 0; break;
    case 0xcf: bytes = 8; is_signed = 0; break;
    case 0xd0: bytes = 1; is_signed = 1; break;
    case 0xd1: bytes = 2; is_signed = 1; break;
    case 0xd2: bytes = 4; is_signed = 1; break;
    case 0xd3: bytes = 8; is_signed = 1; break;
    default: return 0;
    }
    if (c->end - c->p < 1 + bytes)
        return 0;
    uint64_t u = be(c->p + 1, bytes);
    if (is_signed) {
        int shift = 64 - 8 * bytes;  /* sign-extend */
        *v = shift ? (int64_t)(u << shift) >> shift : (int64_t)u;
    } else {
        if (u > (uint64_t)INT64_MAX)
            return 0;
        *v = (int64_t)u;
    }
    c->p += 1 + bytes;
    return 1;
}

static double as_double(const unsigned char *p)
{
    uint64_t u = be(p, 8);
    double d;
    memcpy(&d, &u, sizeof d);
    return d;
}

/* A float64 (0xcb); a float32 is valid msgpack too, but not what the world sends. */
static int read_double(cursor *c, double *v)
{
    if (c->end - c->p < 9 || c->p[0] != 0xcb)
        return 0;
    *v = as_double(c->p + 1);
    c->p += 9;
    return 1;
}

static int scalar_ok(int64_t x)
{
    return -ABSURD_SCALAR <= x && x <= ABSURD_SCALAR;
}

/* A list of `width` float64s; row[0..2] gets elements i..i+2. `checked`: every element of
 * this list was seen to be a float64 already (the same bytes object, read for another agent
 * of the host), so only row i's are looked at again. */
static int read_floats(cursor *c, Py_ssize_t width, Py_ssize_t i, double row[3], int checked)
{
    Py_ssize_t len;
    if (!read_array(c, &len) || len != width || c->end - c->p < 9 * width)
        return 0;
    const unsigned char *p = c->p;
    if (checked)
        p += 9 * width;
    else
        for (Py_ssize_t j = 0; j < width; j++, p += 9)
            if (p[0] != 0xcb)
                return 0;
    for (int j = 0; j < 3; j++) {
        if (c->p[9 * (i + j)] != 0xcb)
            return 0;
        row[j] = as_double(c->p + 9 * (i + j) + 1);
    }
    c->p = p;
    return 1;
}

/* Start reading `data`, bytes of at most `max`: [SCHEMA_VERSION, tag, ...] of `fields`
 * elements in all (tag a fixstr); leaves the cursor after the tag. 0: not that. */
static int read_head(cursor *c, PyObject *data, Py_ssize_t max, Py_ssize_t fields,
                     const char *tag)
{
    if (!PyBytes_CheckExact(data) || PyBytes_GET_SIZE(data) > max)
        return 0;
    c->p = (const unsigned char *)PyBytes_AS_STRING(data);
    c->end = c->p + PyBytes_GET_SIZE(data);
    Py_ssize_t len, n = (Py_ssize_t)strlen(tag);
    int64_t version;
    if (!read_array(c, &len) || len != fields || !read_int(c, &version)
            || version != SCHEMA_VERSION)
        return 0;
    if (c->end - c->p < 1 + n || c->p[0] != (0xa0 | n) || memcmp(c->p + 1, tag, n) != 0)
        return 0;
    c->p += 1 + n;
    return 1;
}

/* A Python int within int64 (0: not one; the caller hands the case back to Python). */
static int exact_int(PyObject *o, int64_t *v)
{
    if (!PyLong_CheckExact(o))
        return 0;
    int overflow;
    long long x = PyLong_AsLongLongAndOverflow(o, &overflow);
    if (overflow || (x == -1 && PyErr_Occurred())) {
        PyErr_Clear();
        return 0;
    }
    *v = x;
    return 1;
}

static PyObject *list3(const double v[3])
{
    return Py_BuildValue("[ddd]", v[0], v[1], v[2]);
}

/* ---- the registry: references to fall back on, classes to build ---- */

enum { FOLLOWER_INPUT, LEADER_INPUT, SATURATE, STEP, RELATIVE_MEASUREMENTS, ENCODE, DECODE,
       SENSE_ROWS, ALL_FINITE, QUIET_GET, N_FALLBACKS };
static const char *fallback_names[N_FALLBACKS] = {
    "follower_input", "leader_input", "saturate", "step", "relative_measurements", "encode",
    "decode", "sense_rows", "all_finite", "quiet_get"};
static PyObject *fallbacks[N_FALLBACKS];
static PyObject *command_type, *sense_type;
/* class -> (tag bytes, ((field name, kind 'i' | 'f' | 'v'), ...)): what encode() writes */
static PyObject *layouts;

/* The reference's answer for these arguments (the case is not the usual one). */
static PyObject *decline(int which, PyObject *args, PyObject *kw)
{
    if (!fallbacks[which]) {
        PyErr_Format(PyExc_RuntimeError, "swarm._fast.%s: no reference registered",
                     fallback_names[which]);
        return NULL;
    }
    return PyObject_Call(fallbacks[which], args, kw);
}

static PyObject *fallback(PyObject *self, PyObject *args)
{
    const char *name;
    PyObject *func;
    if (!PyArg_ParseTuple(args, "sO", &name, &func))
        return NULL;
    for (int i = 0; i < N_FALLBACKS; i++) {
        if (strcmp(name, fallback_names[i]) == 0) {
            Py_INCREF(func);
            Py_XSETREF(fallbacks[i], func);
            Py_RETURN_NONE;
        }
    }
    PyErr_Format(PyExc_KeyError, "swarm._fast has no function %s", name);
    return NULL;
}

static PyObject *bind(PyObject *self, PyObject *args, PyObject *kw)
{
    static char *names[] = {"Command", "Sense", "layouts", NULL};
    PyObject *cmd, *sense, *lay;
    if (!PyArg_ParseTupleAndKeywords(args, kw, "$OOO!", names, &cmd, &sense, &PyDict_Type, &lay))
        return NULL;
    Py_INCREF(lay);
    Py_XSETREF(layouts, lay);
    Py_INCREF(cmd);
    Py_XSETREF(command_type, cmd);
    Py_INCREF(sense);
    Py_XSETREF(sense_type, sense);
    Py_RETURN_NONE;
}

/* Positional arguments only, `lo` to `hi` of them (anything else goes to the reference). */
static int plain_args(PyObject *args, PyObject *kw, Py_ssize_t lo, Py_ssize_t hi)
{
    Py_ssize_t n = PyTuple_GET_SIZE(args);
    return (!kw || PyDict_GET_SIZE(kw) == 0) && lo <= n && n <= hi;
}

/* ---- reading Python values ---- */

/* A 3-vector: a list or tuple of 3 floats, or a 1-D float64 buffer of 3 (0: not one). */
static int vec3(PyObject *o, double v[3])
{
    if (PyList_CheckExact(o) || PyTuple_CheckExact(o)) {
        if (PySequence_Fast_GET_SIZE(o) != 3)
            return 0;
        PyObject **items = PySequence_Fast_ITEMS(o);
        for (int j = 0; j < 3; j++) {
            if (!PyFloat_Check(items[j]))
                return 0;
            v[j] = PyFloat_AS_DOUBLE(items[j]);
        }
        return 1;
    }
    if (!PyObject_CheckBuffer(o))
        return 0;
    Py_buffer view;
    if (PyObject_GetBuffer(o, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) {
        PyErr_Clear();
        return 0;
    }
    int ok = view.ndim == 1 && view.shape[0] == 3 && view.itemsize == 8 && view.format
             && strcmp(view.format, "d") == 0;
    if (ok)
        memcpy(v, view.buf, 3 * sizeof(double));
    PyBuffer_Release(&view);
    return ok;
}

/* A float, or an int that converts exactly as numpy converts it (0: anything else). */
static int number(PyObject *o, double *v)
{
    if (PyFloat_Check(o)) {
        *v = PyFloat_AS_DOUBLE(o);
        return 1;
    }
    if (!PyLong_CheckExact(o))
        return 0;
    int overflow;
    long long x = PyLong_AsLongLongAndOverflow(o, &overflow);
    if (overflow || (x == -1 && PyErr_Occurred()) || x > (1LL << 53) || x < -(1LL << 53)) {
        PyErr_Clear();
        return 0;
    }
    *v = (double)x;
    return 1;
}

/* ---- the law (agents/control.py) ---- */

/* np.maximum and np.minimum of two numbers that are not NaN: of two equal ones (0.0 and -0.0),
 * the second */
static double max_of(double a, double b) { return a > b ? a : b; }
static double min_of(double a, double b) { return a < b ? a : b; }

/* Whether any of n numbers is NaN (such inputs are the reference's: NaN propagates through
 * numpy's maximum and minimum, not through these). */
static int nan_in(const double *x, int n)
{
    for (int i = 0; i < n; i++)
        if (isnan(x[i]))
            return 1;
    return 0;
}

static PyObject *result_u(const double u[3])
{
    /* A NaN's sign and payload depend on which operand of a commutative + or * the compiler
     * put first, which need not be numpy's choice: such a result is the reference's. */
    if (isnan(u[0]) || isnan(u[1]) || isnan(u[2]))
        return NULL;
    return list3(u);
}

static PyObject *follower_input(PyObject *self, PyObject *args, PyObject *kw)
{
    double e[3], nu[3], es[3], un[3], kp, kv, ko, eta, r, d_floor, a_max = 0.0;
    if (!plain_args(args, kw, 13, 14))
        return decline(FOLLOWER_INPUT, args, kw);
    PyObject **a = &PyTuple_GET_ITEM(args, 0);
    PyObject *amax_o = a[12];
    if (a[3] != Py_None || (PyTuple_GET_SIZE(args) == 14 && a[13] != Py_None)
            || !vec3(a[0], e) || !vec3(a[1], nu) || !vec3(a[2], es) || !vec3(a[5], un)
            || !number(a[6], &kp) || !number(a[7], &kv) || !number(a[8], &ko)
            || !number(a[9], &eta) || !number(a[10], &r) || !number(a[11], &d_floor)
            || !(amax_o == Py_None || number(amax_o, &a_max)))
        return decline(FOLLOWER_INPUT, args, kw);
    double scalars[7] = {kp, kv, ko, eta, r, d_floor, a_max};
    if (nan_in(e, 3) || nan_in(nu, 3) || nan_in(es, 3) || nan_in(un, 3) || nan_in(scalars, 7))
        return decline(FOLLOWER_INPUT, args, kw);

    /* nominal(): -kp h(|e~|^2) e~ - kv h(|nu|) nu + 0.0 + u_neighbour */
    double t0 = e[0] - es[0], t1 = e[1] - es[1], t2 = e[2] - es[2];
    double hp = eta / sqrt(1.0 + (t0 * t0 + t1 * t1 + t2 * t2));
    double hv = eta / sqrt(1.0 + sqrt(nu[0] * nu[0] + nu[1] * nu[1] + nu[2] * nu[2]));
    double ka = -kp * hp, kb = kv * hv, u[3];
    u[0] = ka * t0 - kb * nu[0] + 0.0 + un[0];
    u[1] = ka * t1 - kb * nu[1] + 0.0 + un[1];
    u[2] = ka * t2 - kb * nu[2] + 0.0 + un[2];
    /* relative_state() and divergent_flow() */
    double dist = sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
    if (dist == 0.0)
        return decline(FOLLOWER_INPUT, args, kw);
    double g0 = e[0] / dist, g1 = e[1] / dist, g2 = e[2] / dist;
    double den = max_of(dist - r, d_floor);
    if (den == 0.0)
        return decline(FOLLOWER_INPUT, args, kw);
    double phi = (g0 * nu[0] + g1 * nu[1] + g2 * nu[2]) / den;
    if (ko != 0.0) {  /* barrier_term(): -ko g phi, as (-ko g) phi */
        double k = -ko;
        u[0] = u[0] + k * g0 * phi;
        u[1] = u[1] + k * g1 * phi;
        u[2] = u[2] + k * g2 * phi;
    }
    if (nan_in(u, 3) || isnan(phi))  /* (clipping would hide a NaN that numpy propagates) */
        return decline(FOLLOWER_INPUT, args, kw);
    if (amax_o != Py_None)
        for (int j = 0; j < 3; j++)
            u[j] = min_of(max_of(u[j], -a_max), a_max);
    PyObject *ul = result_u(u);
    if (!ul)
        return PyErr_Occurred() ? NULL : decline(FOLLOWER_INPUT, args, kw);
    return Py_BuildValue("(Nd)", ul, phi);
}

static PyObject *leader_input(PyObject *self, PyObject *args, PyObject *kw)
{
    double p[3], v[3], pr[3], vr[3], ar[3], kp, kv, u[3];
    if (!plain_args(args, kw, 7, 7))
        return decline(LEADER_INPUT, args, kw);
    PyObject **a = &PyTuple_GET_ITEM(args, 0);
    if (!vec3(a[0], p) || !vec3(a[1], v) || !vec3(a[2], pr) || !vec3(a[3], vr)
            || !vec3(a[4], ar) || !number(a[5], &kp) || !number(a[6], &kv))
        return decline(LEADER_INPUT, args, kw);
    double gains[2] = {kp, kv};
    if (nan_in(p, 3) || nan_in(v, 3) || nan_in(pr, 3) || nan_in(vr, 3) || nan_in(ar, 3)
            || nan_in(gains, 2))
        return decline(LEADER_INPUT, args, kw);
    for (int j = 0; j < 3; j++)
        u[j] = ar[j] - kp * (p[j] - pr[j]) - kv * (v[j] - vr[j]);
    PyObject *ul = result_u(u);
    return ul || PyErr_Occurred() ? ul : decline(LEADER_INPUT, args, kw);
}

static PyObject *saturate(PyObject *self, PyObject *args, PyObject *kw)
{
    double u[3], a_max = 0.0;
    if (!plain_args(args, kw, 2, 2))
        return decline(SATURATE, args, kw);
    PyObject *amax_o = PyTuple_GET_ITEM(args, 1);
    if (!vec3(PyTuple_GET_ITEM(args, 0), u) || !(amax_o == Py_None || number(amax_o, &a_max))
            || nan_in(u, 3) || isnan(a_max))
        return decline(SATURATE, args, kw);
    if (amax_o != Py_None)
        for (int j = 0; j < 3; j++)
            u[j] = min_of(max_of(u[j], -a_max), a_max);
    PyObject *ul = result_u(u);
    return ul || PyErr_Occurred() ? ul : decline(SATURATE, args, kw);
}

/* ---- the world (world/dynamics.py, world/sensing.py) ---- */

/* A C-contiguous float64 buffer (0: not one; no error set). */
static int doubles(PyObject *o, Py_buffer *view, int writable)
{
    if (!PyObject_CheckBuffer(o))
        return 0;
    if (PyObject_GetBuffer(o, view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT
                           | (writable ? PyBUF_WRITABLE : 0)) < 0) {
        PyErr_Clear();
        return 0;
    }
    if (view->itemsize != 8 || !view->format || strcmp(view->format, "d") != 0) {
        PyBuffer_Release(view);
        return 0;
    }
    return 1;
}

static int same_shape(Py_buffer *a, Py_buffer *b)
{
    if (a->ndim != b->ndim)
        return 0;
    for (int i = 0; i < a->ndim; i++)
        if (a->shape[i] != b->shape[i])
            return 0;
    return 1;
}

/* A new array like `like` (its copy), and its writable buffer; NULL on failure. */
static PyObject *new_like(PyObject *like, Py_buffer *view)
{
    PyObject *out = PyObject_CallMethod(like, "copy", NULL);
    if (!out)
        return NULL;
    if (!doubles(out, view, 1)) {
        Py_DECREF(out);
        return NULL;
    }
    return out;
}

static int any_nan(const double *x, Py_ssize_t n)
{
    for (Py_ssize_t i = 0; i < n; i++)
        if (isnan(x[i]))
            return 1;
    return 0;
}

/* step(p, v, u, dt): (p + v dt + u (0.5 dt dt), v + u dt), element by element. */
static PyObject *step(PyObject *self, PyObject *args, PyObject *kw)
{
    Py_buffer p, v, u, po, vo;
    double dt;
    if (!plain_args(args, kw, 4, 4) || !number(PyTuple_GET_ITEM(args, 3), &dt))
        return decline(STEP, args, kw);
    if (!doubles(PyTuple_GET_ITEM(args, 0), &p, 0))
        return decline(STEP, args, kw);
    if (!doubles(PyTuple_GET_ITEM(args, 1), &v, 0)) {
        PyBuffer_Release(&p);
        return decline(STEP, args, kw);
    }
    if (!doubles(PyTuple_GET_ITEM(args, 2), &u, 0)) {
        PyBuffer_Release(&p);
        PyBuffer_Release(&v);
        return decline(STEP, args, kw);
    }
    PyObject *pn = NULL, *vn = NULL, *result = NULL;
    /* a 0-d array: the reference gives numpy scalars, not arrays */
    int declined = p.ndim == 0 || !same_shape(&p, &v) || !same_shape(&p, &u) || isnan(dt);
    if (!declined && (pn = new_like(PyTuple_GET_ITEM(args, 0), &po)) != NULL) {
        if ((vn = new_like(PyTuple_GET_ITEM(args, 1), &vo)) != NULL) {
            const double *pp = p.buf, *vv = v.buf, *uu = u.buf;
            double *pw = po.buf, *vw = vo.buf, c = 0.5 * dt * dt;
            Py_ssize_t n = p.len / 8;
            for (Py_ssize_t i = 0; i < n; i++) {
                pw[i] = pp[i] + vv[i] * dt + uu[i] * c;
                vw[i] = vv[i] + uu[i] * dt;
            }
            declined = any_nan(pw, n) || any_nan(vw, n);
            PyBuffer_Release(&vo);
        }
        PyBuffer_Release(&po);
    }
    PyBuffer_Release(&p);
    PyBuffer_Release(&v);
    PyBuffer_Release(&u);
    if (!declined && pn && vn)
        result = PyTuple_Pack(2, pn, vn);
    Py_XDECREF(pn);
    Py_XDECREF(vn);
    if (result || PyErr_Occurred())
        return result;
    return decline(STEP, args, kw);
}

/* all_finite(*arrays): whether every value of every argument is finite. Each argument is a
 * C-contiguous float64 numpy array of at least one dimension, or a list or tuple of floats;
 * the arguments are looked at in order and the answer is False at the first one holding a
 * value that is not finite (where the reference answers it too). Anything else (another dtype
 * or array type, a 0-d array, a nested list, a keyword) is the reference's, from the first
 * argument on. */
static PyObject *all_finite(PyObject *self, PyObject *args, PyObject *kw)
{
    if (kw && PyDict_GET_SIZE(kw) != 0)
        return decline(ALL_FINITE, args, kw);
    Py_ssize_t n = PyTuple_GET_SIZE(args);
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *o = PyTuple_GET_ITEM(args, i);
        if (PyList_CheckExact(o) || PyTuple_CheckExact(o)) {
            Py_ssize_t m = PySequence_Fast_GET_SIZE(o);
            PyObject **items = PySequence_Fast_ITEMS(o);
            int finite = 1;
            for (Py_ssize_t j = 0; j < m; j++) {
                if (!PyFloat_Check(items[j]))
                    return decline(ALL_FINITE, args, kw);
                finite = finite && isfinite(PyFloat_AS_DOUBLE(items[j]));
            }
            if (!finite)
                Py_RETURN_FALSE;
            continue;
        }
        Py_buffer view;
        if (strcmp(Py_TYPE(o)->tp_name, "numpy.ndarray") != 0 || !doubles(o, &view, 0))
            return decline(ALL_FINITE, args, kw);
        if (view.ndim == 0) {
            PyBuffer_Release(&view);
            return decline(ALL_FINITE, args, kw);
        }
        const double *x = view.buf;
        Py_ssize_t m = view.len / 8;
        int finite = 1;
        for (Py_ssize_t j = 0; j < m && finite; j++)
            finite = isfinite(x[j]);
        PyBuffer_Release(&view);
        if (!finite)
            Py_RETURN_FALSE;
    }
    Py_RETURN_TRUE;
}

/* quiet_get(q, timeout): q.get(timeout=timeout) with the signals of
 * swarm.bus.zenoh_inbox.CAUGHT blocked in this thread while it waits (the same list; the
 * tests read the thread's mask during the wait), then the mask as it was. */
static PyObject *quiet_get(PyObject *self, PyObject *args, PyObject *kw)
{
    static const int caught[] = {SIGINT, SIGTERM, SIGCHLD, SIGHUP,
                                 SIGQUIT, SIGUSR1, SIGUSR2, SIGALRM};
    static PyObject *get_name;
    if ((kw && PyDict_GET_SIZE(kw) != 0) || PyTuple_GET_SIZE(args) != 2)
        return decline(QUIET_GET, args, kw);
    if (!get_name && !(get_name = PyUnicode_InternFromString("get")))
        return NULL;
    sigset_t block, before;
    sigemptyset(&block);
    for (size_t i = 0; i < sizeof caught / sizeof caught[0]; i++)
        sigaddset(&block, caught[i]);
    if (pthread_sigmask(SIG_BLOCK, &block, &before) != 0)
        return decline(QUIET_GET, args, kw);
    PyObject *item = PyObject_CallMethodObjArgs(PyTuple_GET_ITEM(args, 0), get_name, Py_True,
                                                PyTuple_GET_ITEM(args, 1), NULL);
    pthread_sigmask(SIG_SETMASK, &before, NULL);
    return item;
}

/* relative_measurements(p, v, parent) for (N, 3) states: e_i = p_i - p_parent(i) and
 * nu_i = v_i - v_parent(i) for i >= 1, the leader's own p_1, v_1 in row 0. */
static PyObject *relative_measurements(PyObject *self, PyObject *args, PyObject *kw)
{
    Py_buffer p, v, parent, eo, no;
    if (!plain_args(args, kw, 3, 3) || !doubles(PyTuple_GET_ITEM(args, 0), &p, 0))
        return decline(RELATIVE_MEASUREMENTS, args, kw);
    if (!doubles(PyTuple_GET_ITEM(args, 1), &v, 0)) {
        PyBuffer_Release(&p);
        return decline(RELATIVE_MEASUREMENTS, args, kw);
    }
    PyObject *parent_o = PyTuple_GET_ITEM(args, 2), *e = NULL, *nu = NULL, *result = NULL;
    int declined = 1;
    if (PyObject_CheckBuffer(parent_o)
            && PyObject_GetBuffer(parent_o, &parent, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) == 0) {
        Py_ssize_t n = p.ndim == 2 ? p.shape[0] : 0;
        declined = !(p.ndim == 2 && p.shape[1] == 3 && same_shape(&p, &v) && n >= 1
                     && parent.ndim == 1 && parent.shape[0] == n && parent.itemsize == 8
                     && parent.format && (strcmp(parent.format, "l") == 0
                                          || strcmp(parent.format, "q") == 0));
        const int64_t *par = parent.buf;
        /* the leader's row is overwritten, but the reference indexes with it: in -n..n-1 */
        declined = declined || par[0] < -n || par[0] >= n;
        for (Py_ssize_t i = 1; !declined && i < n; i++)
            declined = par[i] < 0 || par[i] >= n;
        if (!declined && (e = new_like(PyTuple_GET_ITEM(args, 0), &eo)) != NULL) {
            if ((nu = new_like(PyTuple_GET_ITEM(args, 1), &no)) != NULL) {
                const double *pp = p.buf, *vv = v.buf;
                double *ew = eo.buf, *nw = no.buf;
                for (Py_ssize_t i = 1; i < n; i++)
                    for (int j = 0; j < 3; j++) {
                        ew[3 * i + j] = pp[3 * i + j] - pp[3 * par[i] + j];
                        nw[3 * i + j] = vv[3 * i + j] - vv[3 * par[i] + j];
                    }
                declined = any_nan(ew, 3 * n) || any_nan(nw, 3 * n);
                PyBuffer_Release(&no);
            }
            PyBuffer_Release(&eo);
        }
        PyBuffer_Release(&parent);
    } else {
        PyErr_Clear();
    }
    PyBuffer_Release(&p);
    PyBuffer_Release(&v);
    if (!declined && e && nu)
        result = PyTuple_Pack(2, e, nu);
    Py_XDECREF(e);
    Py_XDECREF(nu);
    if (result || PyErr_Occurred())
        return result;
    return decline(RELATIVE_MEASUREMENTS, args, kw);
}

/* ---- writing msgpack, as msgpack-python's Packer does ---- */

typedef struct {
    unsigned char data[128];
    Py_ssize_t len;
} buffer;

static void put_be(buffer *b, unsigned char head, uint64_t v, int bytes)
{
    b->data[b->len++] = head;
    for (int i = bytes - 1; i >= 0; i--)
        b->data[b->len++] = (unsigned char)(v >> (8 * i));
}

static void put_int(buffer *b, int64_t d)
{
    if (d < -(1LL << 5)) {
        if (d < -(1LL << 15))
            put_be(b, d < -(1LL << 31) ? 0xd3 : 0xd2, (uint64_t)d, d < -(1LL << 31) ? 8 : 4);
        else
            put_be(b, d < -(1LL << 7) ? 0xd1 : 0xd0, (uint64_t)d, d < -(1LL << 7) ? 2 : 1);
    } else if (d < (1 << 7)) {
        b->data[b->len++] = (unsigned char)(d & 0xff);  /* positive or negative fixint */
    } else if (d < (1 << 16)) {
        put_be(b, d < (1 << 8) ? 0xcc : 0xcd, (uint64_t)d, d < (1 << 8) ? 1 : 2);
    } else {
        put_be(b, d < (1LL << 32) ? 0xce : 0xcf, (uint64_t)d, d < (1LL << 32) ? 4 : 8);
    }
}

static void put_double(buffer *b, double x)
{
    uint64_t u;
    memcpy(&u, &x, sizeof u);
    put_be(b, 0xcb, u, 8);
}

/* ---- the codec (swarm/wire/codec.py) ---- */

static int exact_float(PyObject *o, double *v)
{
    if (!PyFloat_Check(o))
        return 0;
    *v = PyFloat_AS_DOUBLE(o);
    return 1;
}

/* A growing output of msgpack bytes. */
typedef struct {
    unsigned char *data;
    Py_ssize_t len, cap;
} out_buf;

static int reserve(out_buf *o, Py_ssize_t more)
{
    if (o->len + more <= o->cap)
        return 1;
    Py_ssize_t cap = 2 * (o->len + more);
    unsigned char *data = PyMem_Realloc(o->data, cap);
    if (!data)
        return 0;
    o->data = data;
    o->cap = cap;
    return 1;
}

static void out_scalar(out_buf *o, void (*put)(buffer *, int64_t), int64_t x)
{
    buffer b = {{0}, 0};
    put(&b, x);
    memcpy(o->data + o->len, b.data, b.len);
    o->len += b.len;
}

static void out_double(out_buf *o, double x)
{
    buffer b = {{0}, 0};
    put_double(&b, x);
    memcpy(o->data + o->len, b.data, b.len);
    o->len += b.len;
}

static void out_array_head(out_buf *o, Py_ssize_t n)
{
    if (n < 16) {
        o->data[o->len++] = (unsigned char)(0x90 | n);
    } else {
        buffer b = {{0}, 0};
        put_be(&b, n < 65536 ? 0xdc : 0xdd, (uint64_t)n, n < 65536 ? 2 : 4);
        memcpy(o->data + o->len, b.data, b.len);
        o->len += b.len;
    }
}

/* A vector field: a list of floats, or a C-contiguous float64 buffer (0: anything else). */
static int out_vector(out_buf *o, PyObject *v)
{
    if (PyList_CheckExact(v)) {
        Py_ssize_t n = PyList_GET_SIZE(v);
        if (n > UINT32_MAX || !reserve(o, 5 + 9 * n))
            return 0;
        out_array_head(o, n);
        for (Py_ssize_t i = 0; i < n; i++) {
            PyObject *x = PyList_GET_ITEM(v, i);
            if (!PyFloat_Check(x))
                return 0;
            out_double(o, PyFloat_AS_DOUBLE(x));
        }
        return 1;
    }
    Py_buffer view;
    if (!doubles(v, &view, 0))
        return 0;
    Py_ssize_t n = view.len / 8;
    int ok = n <= UINT32_MAX && reserve(o, 5 + 9 * n);
    if (ok) {
        out_array_head(o, n);
        const double *x = view.buf;
        for (Py_ssize_t i = 0; i < n; i++)
            out_double(o, x[i]);
    }
    PyBuffer_Release(&view);
    return ok;
}

/* [SCHEMA_VERSION, tag, field, ...] of a message whose class has a layout (bind()). */
static PyObject *encode(PyObject *self, PyObject *args, PyObject *kw)
{
    if (!plain_args(args, kw, 1, 1) || !layouts)
        return decline(ENCODE, args, kw);
    PyObject *msg = PyTuple_GET_ITEM(args, 0);
    PyObject *layout = PyDict_GetItem(layouts, (PyObject *)Py_TYPE(msg));
    if (!layout)
        return decline(ENCODE, args, kw);
    PyObject *tag = PyTuple_GET_ITEM(layout, 0), *fields = PyTuple_GET_ITEM(layout, 1);
    PyObject *dict = PyObject_GenericGetDict(msg, NULL);
    if (!dict)
        return NULL;
    Py_ssize_t nf = PyTuple_GET_SIZE(fields), tlen = PyBytes_GET_SIZE(tag);
    out_buf o = {NULL, 0, 0};
    int ok = tlen < 32 && reserve(&o, 64 + 9 * nf);
    if (ok) {
        out_array_head(&o, nf + 2);
        out_scalar(&o, put_int, SCHEMA_VERSION);
        o.data[o.len++] = (unsigned char)(0xa0 | tlen);
        memcpy(o.data + o.len, PyBytes_AS_STRING(tag), tlen);
        o.len += tlen;
    }
    for (Py_ssize_t i = 0; ok && i < nf; i++) {
        PyObject *spec = PyTuple_GET_ITEM(fields, i);
        PyObject *value = PyDict_GetItem(dict, PyTuple_GET_ITEM(spec, 0));
        char kind = PyBytes_AS_STRING(PyTuple_GET_ITEM(spec, 1))[0];
        int64_t n;
        double x;
        if (!value || !reserve(&o, 9))
            ok = 0;
        else if (kind == 'i')
            ok = exact_int(value, &n) && (out_scalar(&o, put_int, n), 1);
        else if (kind == 'f')
            ok = exact_float(value, &x) && (out_double(&o, x), 1);
        else
            ok = out_vector(&o, value);
    }
    Py_DECREF(dict);
    PyObject *result = ok ? PyBytes_FromStringAndSize((const char *)o.data, o.len) : NULL;
    PyMem_Free(o.data);
    if (result || PyErr_Occurred())
        return result;
    return decline(ENCODE, args, kw);
}

/* An instance of message class `cls` with fields items[0..n-1] (in its layout's order, bind()),
 * taking the references of the n new items (NULL if one failed to be made). It fills the
 * instance dict as the class's generated __init__ does (swarm/wire/messages.py), without the
 * Python call. */
static PyObject *build(PyObject *cls, PyObject **items, Py_ssize_t n)
{
    PyObject *result = NULL, *layout = layouts ? PyDict_GetItem(layouts, cls) : NULL;
    Py_ssize_t i;
    for (i = 0; i < n && items[i]; i++)
        ;
    if (i == n && layout && PyTuple_GET_SIZE(PyTuple_GET_ITEM(layout, 1)) == n) {
        PyObject *fields = PyTuple_GET_ITEM(layout, 1);
        PyTypeObject *type = (PyTypeObject *)cls;
        PyObject *obj = type->tp_alloc(type, 0);
        PyObject *dict = obj ? PyObject_GenericGetDict(obj, NULL) : NULL;
        int ok = dict != NULL;
        for (i = 0; ok && i < n; i++)
            ok = PyDict_SetItem(dict, PyTuple_GET_ITEM(PyTuple_GET_ITEM(fields, i), 0),
                                items[i]) == 0;
        Py_XDECREF(dict);
        if (ok)
            result = obj;
        else
            Py_XDECREF(obj);
    } else if (i == n) {
        PyErr_SetString(PyExc_RuntimeError, "swarm._fast: no layout bound for a class");
    }
    for (i = 0; i < n; i++)
        Py_XDECREF(items[i]);
    return result;
}

/* Whether `expect` admits a Command: None, the class, or a tuple holding it. */
static int admits_command(PyObject *expect)
{
    if (expect == Py_None || expect == command_type)
        return 1;
    if (!PyTuple_CheckExact(expect))
        return 0;
    for (Py_ssize_t i = 0; i < PyTuple_GET_SIZE(expect); i++)
        if (PyTuple_GET_ITEM(expect, i) == command_type)
            return 1;
    return 0;
}

static PyObject *decode(PyObject *self, PyObject *args, PyObject *kw)
{
    cursor c;
    Py_ssize_t ulen;
    int64_t agent, seq, tick;
    double t, u[3], phi;
    if (!plain_args(args, kw, 1, 2) || !command_type
            || !admits_command(PyTuple_GET_SIZE(args) == 2 ? PyTuple_GET_ITEM(args, 1)
                                                          : Py_None)
            || !read_head(&c, PyTuple_GET_ITEM(args, 0), 256, 8, "cmd"))
        return decline(DECODE, args, kw);
    if (!read_int(&c, &agent) || !read_int(&c, &seq) || !read_int(&c, &tick)
            || !read_double(&c, &t) || !read_array(&c, &ulen) || ulen != 3
            || !read_double(&c, &u[0]) || !read_double(&c, &u[1]) || !read_double(&c, &u[2])
            || !read_double(&c, &phi) || c.p != c.end
            || !scalar_ok(agent) || !scalar_ok(seq) || !scalar_ok(tick) || !isfinite(t)
            || !isfinite(phi) || !isfinite(u[0]) || !isfinite(u[1]) || !isfinite(u[2]))
        return decline(DECODE, args, kw);
    PyObject *items[6] = {PyLong_FromLongLong(agent), PyLong_FromLongLong(seq),
                          PyLong_FromLongLong(tick), PyFloat_FromDouble(t), list3(u),
                          PyFloat_FromDouble(phi)};
    return build(command_type, items, 6);
}

/* The last SenseAll whose every element sense_rows saw to be a float64, for n agents. */
static struct {
    PyObject *data;
    int64_t n;
} shaped = {NULL, 0};

static PyObject *sense_rows(PyObject *self, PyObject *args, PyObject *kw)
{
    int64_t agent_id, n;
    if (!plain_args(args, kw, 4, 4) || !sense_type
            || !exact_int(PyTuple_GET_ITEM(args, 1), &agent_id)
            || !exact_int(PyTuple_GET_ITEM(args, 2), &n)
            /* an id outside 1..n has no row */
            || n < 1 || n > PY_SSIZE_T_MAX / 27 || agent_id < 1 || agent_id > n)
        return decline(SENSE_ROWS, args, kw);
    cursor c;
    Py_ssize_t width = 3 * (Py_ssize_t)n, i = 3 * (Py_ssize_t)(agent_id - 1);
    int64_t seq, tick;
    double t, e[3], nu[3];
    PyObject *data = PyTuple_GET_ITEM(args, 0);
    /* The agents of a host read one message in turn: its shape is checked for the first. */
    int checked = data == shaped.data && n == shaped.n;
    if (!read_head(&c, data, MAX_MESSAGE_BYTES, 7, "senseall")
            || !read_int(&c, &seq) || !read_int(&c, &tick) || !read_double(&c, &t)
            || !scalar_ok(seq) || !scalar_ok(tick) || !isfinite(t)
            || !read_floats(&c, width, i, e, checked) || !read_floats(&c, width, i, nu, checked)
            || c.p != c.end)
        return decline(SENSE_ROWS, args, kw);
    if (!checked) {  /* held, so that its address names these bytes until the next one */
        Py_INCREF(data);
        Py_XSETREF(shaped.data, data);
        shaped.n = n;
    }
    for (int j = 0; j < 3; j++)
        if (!isfinite(e[j]) || !isfinite(nu[j]))
            return decline(SENSE_ROWS, args, kw);
    PyObject *items[6] = {PyLong_FromLongLong(agent_id), PyLong_FromLongLong(seq),
                          PyLong_FromLongLong(tick), PyFloat_FromDouble(t), list3(e), list3(nu)};
    PyObject *row = build(sense_type, items, 6);
    if (!row)
        return NULL;
    PyObject *rows = PyList_New(1);
    if (!rows) {
        Py_DECREF(row);
        return NULL;
    }
    PyList_SET_ITEM(rows, 0, row);
    return rows;
}

#define KW (PyCFunction)(void (*)(void))
static PyMethodDef methods[] = {
    {"fallback", fallback, METH_VARARGS, "fallback(name, reference): what name falls back on."},
    {"bind", KW bind, METH_VARARGS | METH_KEYWORDS, "bind(*, Command, Sense): the classes."},
    {"follower_input", KW follower_input, METH_VARARGS | METH_KEYWORDS,
     "agents.control.follower_input"},
    {"leader_input", KW leader_input, METH_VARARGS | METH_KEYWORDS,
     "agents.control.leader_input"},
    {"saturate", KW saturate, METH_VARARGS | METH_KEYWORDS, "agents.control.saturate"},
    {"step", KW step, METH_VARARGS | METH_KEYWORDS, "world.dynamics.step"},
    {"relative_measurements", KW relative_measurements, METH_VARARGS | METH_KEYWORDS,
     "world.sensing.relative_measurements"},
    {"encode", KW encode, METH_VARARGS | METH_KEYWORDS, "swarm.wire.codec.encode"},
    {"decode", KW decode, METH_VARARGS | METH_KEYWORDS, "swarm.wire.codec.decode"},
    {"sense_rows", KW sense_rows, METH_VARARGS | METH_KEYWORDS, "swarm.wire.codec.sense_rows"},
    {"all_finite", KW all_finite, METH_VARARGS | METH_KEYWORDS, "swarm.vectors.all_finite"},
    {"quiet_get", KW quiet_get, METH_VARARGS | METH_KEYWORDS, "swarm.bus.zenoh_inbox.quiet_get"},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "swarm._fast",
                                    "The C backend of swarm's hot path (see swarm/native.py).",
                                    -1, methods};

PyMODINIT_FUNC PyInit__fast(void)
{
    return PyModule_Create(&module);
}
