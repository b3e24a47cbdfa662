/* swarm._fast: the hot paths of the agents and the world in C (optional; see swarm/native.py).
 *
 * A lockstep tick on the paper's links costs each agent and the world a few microseconds of
 * Python in one hot loop, and three to four times that in the processes (each wake finds the
 * caches cold; see docs/performance-history.md), on every tick. These functions do that work
 * with the same results, and hand everything unusual back to the Python beside them (they
 * return None, and that Python decides, names the error or raises):
 *
 * the agents' lane (agents/agent.py, AgentRole._make_lane)
 *   senseall_row(payload, agent_id, n)     messages.own_senseall()
 *   follower_command(e, nu, e_star, u_nb, kp, kv, eta, r, ko, d_floor, a_max,
 *                    agent, seq, tick, t)  the bytes of the Command of
 *                                          control.follower_static_floats()'s (u, phi)
 *   pack_command(agent, seq, tick, t, u, phi)  Command.packer()'s bytes
 * the world's tick (world/world.py)
 *   command_fields(data)                   messages.decode_command()'s fields
 *   step(p, v, u, dt)                      dynamics.step_floats()
 *   measure(p, v, edges)                   sensing.relative_measurements_floats()
 *
 * Same bits: the arithmetic is the same IEEE double operations in the same order as the
 * Python (built with -ffp-contract=off, so that no multiply-add is fused), and the bytes are
 * what msgpack-python's Packer gives. tests/agents/test_lane_c.py and
 * tests/world/test_fast_c.py hold each function to its Python. */

#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#define SCHEMA_VERSION 1
#define ABSURD 1e9                      /* messages.ABSURD: a state value's magnitude */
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

static int in_range(double x, double limit)
{
    return -limit <= x && x <= limit;  /* NaN fails, as in Python */
}

static int scalar_ok(int64_t x)
{
    return -ABSURD_SCALAR <= x && x <= ABSURD_SCALAR;
}

/* A list of `width` float64s; row[0..2] gets elements i..i+2. */
static int read_floats(cursor *c, Py_ssize_t width, Py_ssize_t i, double row[3])
{
    Py_ssize_t len;
    if (!read_array(c, &len) || len != width || c->end - c->p < 9 * width)
        return 0;
    const unsigned char *p = c->p;
    for (Py_ssize_t j = 0; j < width; j++, p += 9)
        if (p[0] != 0xcb)
            return 0;
    for (int j = 0; j < 3; j++)
        row[j] = as_double(c->p + 9 * (i + j) + 1);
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

static PyObject *senseall_row(PyObject *self, PyObject *args)
{
    PyObject *payload, *agent_o;
    Py_ssize_t n;
    int64_t agent_id;
    if (!PyArg_ParseTuple(args, "OOn", &payload, &agent_o, &n))
        return NULL;
    /* an id outside 1..n has no row (Python: 0 <= 3 (id - 1) < 3 n fails) */
    if (n < 1 || n > PY_SSIZE_T_MAX / 27 || !exact_int(agent_o, &agent_id) || agent_id < 1
            || agent_id > n)
        Py_RETURN_NONE;
    cursor c;
    Py_ssize_t width = 3 * n, i = 3 * (Py_ssize_t)(agent_id - 1);
    int64_t seq, tick;
    double t, e[3], nu[3];
    if (!read_head(&c, payload, MAX_MESSAGE_BYTES, 7, "senseall"))
        Py_RETURN_NONE;
    if (!read_int(&c, &seq) || !read_int(&c, &tick) || !read_double(&c, &t)
            || !scalar_ok(seq) || !scalar_ok(tick) || !in_range(t, 1e15)
            || !read_floats(&c, width, i, e) || !read_floats(&c, width, i, nu) || c.p != c.end)
        Py_RETURN_NONE;
    for (int j = 0; j < 3; j++)
        if (!in_range(e[j], ABSURD) || !in_range(nu[j], ABSURD))
            Py_RETURN_NONE;
    PyObject *a = list3(e), *b = a ? list3(nu) : NULL;
    if (!b) {
        Py_XDECREF(a);
        return NULL;
    }
    return Py_BuildValue("(LLdNN)", (long long)seq, (long long)tick, t, a, b);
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

/* [1, "cmd", agent, seq, tick, t, [u0, u1, u2], phi] */
static PyObject *command_bytes(int64_t agent, int64_t seq, int64_t tick, double t,
                               const double u[3], double phi)
{
    buffer b = {{0}, 0};
    b.data[b.len++] = 0x98;
    put_int(&b, SCHEMA_VERSION);
    memcpy(b.data + b.len, "\xa3" "cmd", 4);
    b.len += 4;
    put_int(&b, agent);
    put_int(&b, seq);
    put_int(&b, tick);
    put_double(&b, t);
    b.data[b.len++] = 0x93;
    for (int j = 0; j < 3; j++)
        put_double(&b, u[j]);
    put_double(&b, phi);
    return PyBytes_FromStringAndSize((const char *)b.data, b.len);
}

/* Three Python floats from a list or tuple of exactly 3 (0: anything else). */
static int floats3(PyObject *o, double v[3])
{
    if (!(PyList_CheckExact(o) || PyTuple_CheckExact(o)) || PySequence_Fast_GET_SIZE(o) != 3)
        return 0;
    PyObject **items = PySequence_Fast_ITEMS(o);
    for (int j = 0; j < 3; j++) {
        if (!PyFloat_CheckExact(items[j]))
            return 0;
        v[j] = PyFloat_AS_DOUBLE(items[j]);
    }
    return 1;
}

static int exact_float(PyObject *o, double *v)
{
    if (!PyFloat_CheckExact(o))
        return 0;
    *v = PyFloat_AS_DOUBLE(o);
    return 1;
}

static PyObject *pack_command(PyObject *self, PyObject *args)
{
    PyObject *agent_o, *seq_o, *tick_o, *t_o, *u_o, *phi_o;
    int64_t agent, seq, tick;
    double t, u[3], phi;
    if (!PyArg_ParseTuple(args, "OOOOOO", &agent_o, &seq_o, &tick_o, &t_o, &u_o, &phi_o))
        return NULL;
    if (!exact_int(agent_o, &agent) || !exact_int(seq_o, &seq) || !exact_int(tick_o, &tick)
            || !exact_float(t_o, &t) || !PyList_CheckExact(u_o) || !floats3(u_o, u)
            || !exact_float(phi_o, &phi))
        Py_RETURN_NONE;
    return command_bytes(agent, seq, tick, t, u, phi);
}

/* control.follower_static_floats(), operation for operation (see its Python). */
static PyObject *follower_command(PyObject *self, PyObject *args)
{
    PyObject *e_o, *nu_o, *es_o, *un_o, *kp_o, *kv_o, *eta_o, *r_o, *ko_o, *floor_o, *amax_o;
    PyObject *agent_o, *seq_o, *tick_o, *t_o;
    double e[3], nu[3], es[3], un[3], kp, kv, eta, r, ko, d_floor, a_max = 0.0, t;
    int64_t agent, seq, tick;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOOOOO", &e_o, &nu_o, &es_o, &un_o, &kp_o, &kv_o,
                          &eta_o, &r_o, &ko_o, &floor_o, &amax_o, &agent_o, &seq_o, &tick_o,
                          &t_o))
        return NULL;
    if (!floats3(e_o, e) || !floats3(nu_o, nu) || !floats3(es_o, es) || !floats3(un_o, un)
            || !exact_float(kp_o, &kp) || !exact_float(kv_o, &kv) || !exact_float(eta_o, &eta)
            || !exact_float(r_o, &r) || !exact_float(ko_o, &ko)
            || !exact_float(floor_o, &d_floor)
            || !(amax_o == Py_None || exact_float(amax_o, &a_max))
            || !exact_int(agent_o, &agent) || !exact_int(seq_o, &seq)
            || !exact_int(tick_o, &tick) || !exact_float(t_o, &t))
        Py_RETURN_NONE;

    double t0 = e[0] - es[0], t1 = e[1] - es[1], t2 = e[2] - es[2];
    double hp = eta / sqrt(1.0 + (t0 * t0 + t1 * t1 + t2 * t2));
    double hv = eta / sqrt(1.0 + sqrt(nu[0] * nu[0] + nu[1] * nu[1] + nu[2] * nu[2]));
    double a = -kp * hp;
    double b = kv * hv;
    double u[3];
    u[0] = a * t0 - b * nu[0] + 0.0 + un[0];
    u[1] = a * t1 - b * nu[1] + 0.0 + un[1];
    u[2] = a * t2 - b * nu[2] + 0.0 + un[2];
    double dist = sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]);
    if (dist == 0.0)
        Py_RETURN_NONE;  /* Python raises ZeroDivisionError: let it */
    double g0 = e[0] / dist, g1 = e[1] / dist, g2 = e[2] / dist;
    double d = dist - r;
    double den = d_floor > d ? d_floor : d;  /* max(d, d_floor): d unless d_floor > d */
    if (den == 0.0)
        Py_RETURN_NONE;
    double phi = (g0 * nu[0] + g1 * nu[1] + g2 * nu[2]) / den;
    if (ko != 0.0) {  /* `if ko:` (NaN is true in both) */
        double k = -ko;
        u[0] = u[0] + k * g0 * phi;
        u[1] = u[1] + k * g1 * phi;
        u[2] = u[2] + k * g2 * phi;
    }
    if (amax_o != Py_None) {
        double hi = a_max, lo = -hi;
        for (int j = 0; j < 3; j++) {
            double m = lo > u[j] ? lo : u[j];  /* max(u, lo) */
            u[j] = hi < m ? hi : m;            /* min(m, hi) */
        }
    }
    /* A NaN's sign and payload depend on which operand of a commutative + or * the compiler
     * put first, which need not be CPython's choice: such a result is Python's to compute. */
    if (isnan(u[0]) || isnan(u[1]) || isnan(u[2]) || isnan(phi))
        Py_RETURN_NONE;
    return command_bytes(agent, seq, tick, t, u, phi);
}

/* ---- the world's tick ---- */

/* messages.decode_command()'s fields (agent, seq, tick, t, u, phi) of the usual command, or
 * None when it is not the plain layout the agents send (then Python decides). */
static PyObject *command_fields(PyObject *self, PyObject *data)
{
    cursor c;
    Py_ssize_t ulen;
    int64_t agent, seq, tick;
    double t, u[3], phi;
    if (!read_head(&c, data, 256, 8, "cmd"))
        Py_RETURN_NONE;
    if (!read_int(&c, &agent) || !read_int(&c, &seq) || !read_int(&c, &tick)
            || !read_double(&c, &t) || !read_array(&c, &ulen) || ulen != 3
            || !read_double(&c, &u[0]) || !read_double(&c, &u[1]) || !read_double(&c, &u[2])
            || !read_double(&c, &phi) || c.p != c.end)
        Py_RETURN_NONE;
    if (!scalar_ok(agent) || !scalar_ok(seq) || !scalar_ok(tick) || !in_range(t, 1e15)
            || !in_range(phi, 1e15) || !in_range(u[0], ABSURD) || !in_range(u[1], ABSURD)
            || !in_range(u[2], ABSURD))
        Py_RETURN_NONE;
    PyObject *ul = list3(u);
    if (!ul)
        return NULL;
    return Py_BuildValue("(LLLdNd)", (long long)agent, (long long)seq, (long long)tick, t, ul,
                         phi);
}

/* A list of exact floats into a fresh C array (0: not one, or not `len` long). */
static double *float_list(PyObject *o, Py_ssize_t len)
{
    if (!PyList_CheckExact(o) || PyList_GET_SIZE(o) != len)
        return NULL;
    double *out = PyMem_Malloc((len ? len : 1) * sizeof(double));
    if (!out)
        return NULL;
    for (Py_ssize_t j = 0; j < len; j++) {
        PyObject *x = PyList_GET_ITEM(o, j);
        if (!PyFloat_CheckExact(x)) {
            PyMem_Free(out);
            return NULL;
        }
        out[j] = PyFloat_AS_DOUBLE(x);
    }
    return out;
}

static PyObject *new_float_list(const double *x, Py_ssize_t len)
{
    PyObject *out = PyList_New(len);
    if (!out)
        return NULL;
    for (Py_ssize_t j = 0; j < len; j++) {
        PyObject *f = PyFloat_FromDouble(x[j]);
        if (!f) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, j, f);
    }
    return out;
}

/* (list of a, list of b), both of len floats; NULL with the error set. */
static PyObject *two_lists(const double *a, const double *b, Py_ssize_t len)
{
    PyObject *al = new_float_list(a, len), *bl = al ? new_float_list(b, len) : NULL;
    if (!bl) {
        Py_XDECREF(al);
        return NULL;
    }
    return Py_BuildValue("(NN)", al, bl);
}

/* Free the arrays a C function worked in, and give its result: None (hand the case back to
 * Python) where it made none without an error. */
static PyObject *done(PyObject *result, double *a, double *b, double *c, double *d)
{
    PyMem_Free(a);
    PyMem_Free(b);
    PyMem_Free(c);
    PyMem_Free(d);
    if (!result && !PyErr_Occurred())
        Py_RETURN_NONE;
    return result;
}

/* dynamics.step_floats(p, v, u, dt) for lists of exact floats of one length and no NaN in
 * the result, else None. */
static PyObject *step(PyObject *self, PyObject *args)
{
    PyObject *p_o, *v_o, *u_o, *dt_o;
    if (!PyArg_ParseTuple(args, "OOOO", &p_o, &v_o, &u_o, &dt_o))
        return NULL;
    if (!PyList_CheckExact(p_o) || !PyFloat_CheckExact(dt_o))
        Py_RETURN_NONE;
    Py_ssize_t len = PyList_GET_SIZE(p_o);
    double dt = PyFloat_AS_DOUBLE(dt_o);
    double *p = float_list(p_o, len), *v = p ? float_list(v_o, len) : NULL;
    double *u = v ? float_list(u_o, len) : NULL;
    PyObject *result = NULL;
    if (u) {
        double c = 0.5 * dt * dt;
        int nan = 0;
        for (Py_ssize_t j = 0; j < len; j++) {
            double pj = p[j] + v[j] * dt + u[j] * c;
            v[j] = v[j] + u[j] * dt;
            p[j] = pj;
            nan |= isnan(pj) || isnan(v[j]);
        }
        if (!nan)  /* a NaN is Python's to compute (see follower_command) */
            result = two_lists(p, v, len);
    }
    return done(result, p, v, u, NULL);
}

/* sensing.relative_measurements_floats(p, v, edges): the leader's own p[:3], v[:3], then for
 * each (i, j) of edges p[i:i+3] - p[j:j+3] and the same of v; None unless p and v are lists
 * of exact floats of one length, every edge is a pair of ints inside them and no difference
 * is NaN. */
static PyObject *measure(PyObject *self, PyObject *args)
{
    PyObject *p_o, *v_o, *edges_o;
    if (!PyArg_ParseTuple(args, "OOO", &p_o, &v_o, &edges_o))
        return NULL;
    if (!PyList_CheckExact(p_o) || !PyList_CheckExact(edges_o))
        Py_RETURN_NONE;
    Py_ssize_t len = PyList_GET_SIZE(p_o), m = PyList_GET_SIZE(edges_o);
    if (len < 3)
        Py_RETURN_NONE;
    double *p = float_list(p_o, len), *v = p ? float_list(v_o, len) : NULL;
    double *e = v ? PyMem_Malloc(3 * (m + 1) * sizeof(double)) : NULL;
    double *nu = e ? PyMem_Malloc(3 * (m + 1) * sizeof(double)) : NULL;
    PyObject *result = NULL;
    int ok = nu != NULL;
    if (ok) {
        for (int x = 0; x < 3; x++) {
            e[x] = p[x];
            nu[x] = v[x];
        }
        for (Py_ssize_t k = 0; k < m && ok; k++) {
            PyObject *edge = PyList_GET_ITEM(edges_o, k);
            int64_t i, j;
            ok = PyTuple_CheckExact(edge) && PyTuple_GET_SIZE(edge) == 2
                && exact_int(PyTuple_GET_ITEM(edge, 0), &i)
                && exact_int(PyTuple_GET_ITEM(edge, 1), &j)
                && 0 <= i && i <= len - 3 && 0 <= j && j <= len - 3;  /* len >= 3 */
            for (int x = 0; x < 3 && ok; x++) {
                e[3 * (k + 1) + x] = p[i + x] - p[j + x];
                nu[3 * (k + 1) + x] = v[i + x] - v[j + x];
                ok = !isnan(e[3 * (k + 1) + x]) && !isnan(nu[3 * (k + 1) + x]);
            }
        }
        if (ok)
            result = two_lists(e, nu, 3 * (m + 1));
    }
    return done(result, p, v, e, nu);
}

static PyMethodDef methods[] = {
    {"senseall_row", senseall_row, METH_VARARGS,
     "senseall_row(payload, agent_id, n): own_senseall()'s row, or None (ask Python)."},
    {"follower_command", follower_command, METH_VARARGS,
     "The Command bytes of follower_static_floats()'s (u, phi), or None (ask Python)."},
    {"pack_command", pack_command, METH_VARARGS,
     "Command.packer()'s bytes for plain ints, floats and u a list of 3 floats, or None."},
    {"command_fields", command_fields, METH_O,
     "decode_command()'s fields (agent, seq, tick, t, u, phi), or None (ask Python)."},
    {"step", step, METH_VARARGS, "dynamics.step_floats(p, v, u, dt), or None (ask Python)."},
    {"measure", measure, METH_VARARGS,
     "sensing.relative_measurements_floats(p, v, edges), or None (ask Python)."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "swarm._fast",
                                    "The hot paths in C (see swarm/_fast.c and swarm/native.py).", -1,
                                    methods};

PyMODINIT_FUNC PyInit__fast(void)
{
    return PyModule_Create(&module);
}
