/* The servo tick, compiled: one call per tick per device (tchi_web.devices.compiled).
 *
 * `Link` is the host side of protocol v1.1 over a UDP socket (docs/protocol.md): it drains the
 * socket, checks every frame (magic, version, length, CRC-32), classifies its sequence number
 * as SequenceTracker does, keeps the newest SAMPLE and hands DEVICE_INFO payloads to Python; it
 * sends frames with the host's sequence numbers and CRC.
 *
 * `Tick` is one device's healthy tick, as ServoLoop.tick does it in Python: read the link,
 * forward kinematics (eq. 4), every object's contact (ProxyMesh with tissue, regions, friction
 * and shading; PlaneWall; Corner), the ramp-in, the force map (map_force_floats, eqs. 9-20, with
 * its three strategies), tensions clamped to the limits, the COMMAND sent, and the row that
 * Python reads (ROW_* below). Whatever is not a healthy tick (no fresh sample, a fault, a lost
 * link, DEVICE_INFO, unreachable lengths) is left to Python: `run` says so and does nothing
 * else. The Python pipeline is the reference; tests/test_compiled.py holds this file to it.
 *
 * Every tolerance and constant comes from Python when a Tick is made (one definition, with its
 * reasons, in the Python modules). Units: SI (m, N, s, N/m, N·s/m).
 */
#define _GNU_SOURCE /* recvmmsg */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>

#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <netinet/in.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#include "_proxy_api.h"

static TchiProxyAPI *proxy_api;

/* ================================================================== the wire */

#define HEADER_SIZE 18
#define CRC_SIZE 4
#define MAX_FRAME 2048
#define SAMPLE_SIZE 32  /* <3i3fIHH */
#define COMMAND_SIZE 13 /* <B3f */
#define T_SAMPLE 1
#define T_COMMAND 2
#define T_DEVICE_INFO 6
#define WINDOW 256
#define PRUNE_ABOVE 512
#define MAX_SET 1024
#define SLOT 288 /* a frame with the largest payload (256 bytes) fits */
#define SLOTS 256
#define BATCH 16 /* datagrams one recvmmsg takes */

static uint32_t crc_table[256];

static void crc_init(void) {
    for (uint32_t i = 0; i < 256; i++) {
        uint32_t c = i;
        for (int k = 0; k < 8; k++) c = c & 1 ? 0xEDB88320u ^ (c >> 1) : c >> 1;
        crc_table[i] = c;
    }
}

static uint32_t crc32_ieee(const uint8_t *p, size_t n) {
    uint32_t c = 0xFFFFFFFFu;
    for (size_t i = 0; i < n; i++) c = crc_table[(c ^ p[i]) & 0xFF] ^ (c >> 8);
    return c ^ 0xFFFFFFFFu;
}

static inline uint32_t get_u32(const uint8_t *p) {
    uint32_t v;
    memcpy(&v, p, 4);
    return v;
}
static inline uint64_t get_u64(const uint8_t *p) {
    uint64_t v;
    memcpy(&v, p, 8);
    return v;
}
static inline uint16_t get_u16(const uint8_t *p) {
    uint16_t v;
    memcpy(&v, p, 2);
    return v;
}

static inline int64_t monotonic_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * 1000000000 + ts.tv_nsec;
}
/* time.monotonic() as Python computes it from the same clock, s */
static inline double monotonic_s(void) { return (double)monotonic_ns() / 1e9; }

typedef struct {
    PyObject_HEAD
    int fd;
    struct sockaddr_in peer;
    int has_peer;
    long long seq_out; /* the host's frames so far */
    /* SequenceTracker */
    int has_last;
    uint32_t last;
    uint32_t seen[MAX_SET];
    int n_seen;
    uint32_t missing[MAX_SET];
    int n_missing;
    uint32_t max_gap;
    /* LinkStats */
    long long received, lost, duplicated, reordered, late, corrupt, jumped;
    /* the newest sample */
    int has_sample;
    double t;                 /* arrival, s (time.monotonic) */
    long long sample_seq;
    int counts[3];
    double applied[3];
    long long command_age_us;
    int status, faults;
    int has_offset;
    long long offset_us, late_after_us;
    double last_arrival;
    char error[160];
    PyObject *infos; /* accepted DEVICE_INFO payloads not yet taken by Python */
    uint8_t *slots;  /* one drain's valid frames, SLOT bytes each */
    uint8_t *batch; /* BATCH datagrams of MAX_FRAME bytes */
    Py_ssize_t info_size; /* DEVICE_INFO's payload, bytes */
    Py_ssize_t directions_at; /* where its three directions (int8, +1 or -1) are */
} Link;

static int set_has(const uint32_t *set, int n, uint32_t x) {
    for (int i = 0; i < n; i++)
        if (set[i] == x) return 1;
    return 0;
}
static void set_add(uint32_t *set, int *n, uint32_t x) {
    if (!set_has(set, *n, x) && *n < MAX_SET) set[(*n)++] = x;
}
static void set_discard(uint32_t *set, int *n, uint32_t x) {
    for (int i = 0; i < *n; i++)
        if (set[i] == x) {
            set[i] = set[--(*n)];
            return;
        }
}
static void set_keep_window(uint32_t *set, int *n, uint32_t floor) {
    int out = 0;
    for (int i = 0; i < *n; i++)
        if ((uint32_t)(set[i] - floor) <= WINDOW) set[out++] = set[i];
    *n = out;
}

/* SequenceTracker.accept */
static int tracker_accept(Link *l, uint32_t seq) {
    if (set_has(l->seen, l->n_seen, seq)) {
        l->duplicated++;
        return 0;
    }
    if (l->has_last) {
        uint32_t delta = seq - l->last;
        if (delta > 0x7FFFFFFFu) {
            l->reordered++;
            if (set_has(l->missing, l->n_missing, seq)) {
                set_discard(l->missing, &l->n_missing, seq);
                l->lost--;
            }
            set_add(l->seen, &l->n_seen, seq);
            return 0;
        }
        if (delta > l->max_gap) {
            l->jumped++;
            l->n_missing = 0;
        } else {
            l->lost += delta - 1;
            uint32_t gap = delta - 1 < WINDOW ? delta - 1 : WINDOW;
            for (uint32_t k = 1; k <= gap; k++) set_add(l->missing, &l->n_missing, l->last + k);
        }
    }
    l->received++;
    l->last = seq;
    l->has_last = 1;
    set_add(l->seen, &l->n_seen, seq);
    if (l->n_seen > PRUNE_ABOVE) {
        uint32_t floor = seq - WINDOW;
        set_keep_window(l->seen, &l->n_seen, floor);
        set_keep_window(l->missing, &l->n_missing, floor);
    }
    return 1;
}


/* One valid frame (LinkDevice.read's handling), ``now`` the drain's end (s). */
static void link_frame(Link *l, const uint8_t *d, double now) {
    int type = d[3];
    Py_ssize_t length = get_u16(d + 16);
    uint32_t seq = get_u32(d + 4);
    uint64_t ts = get_u64(d + 8);
    if (type == T_DEVICE_INFO) { /* Python unpacks it (a bad one counts as corrupt there) */
        if (!tracker_accept(l, seq)) return;
        PyObject *payload = PyBytes_FromStringAndSize((const char *)d + HEADER_SIZE, length);
        if (!payload || PyList_Append(l->infos, payload) < 0) PyErr_Clear();
        Py_XDECREF(payload);
        return;
    }
    if (!tracker_accept(l, seq)) return;
    const uint8_t *p = d + HEADER_SIZE;
    int32_t c[3];
    float a[3];
    memcpy(c, p, 12);
    memcpy(a, p + 12, 12);
    long long arrival_us = (long long)(now * 1e6);
    long long offset = arrival_us - (long long)ts;
    if (!l->has_offset || offset < l->offset_us) {
        l->offset_us = offset;
        l->has_offset = 1;
    }
    if (offset - l->offset_us > l->late_after_us) l->late++;
    l->has_sample = 1;
    l->t = now;
    l->sample_seq = seq;
    for (int i = 0; i < 3; i++) {
        l->counts[i] = c[i];
        l->applied[i] = a[i];
    }
    l->command_age_us = get_u32(p + 24);
    l->status = get_u16(p + 28);
    l->faults = get_u16(p + 30);
    l->last_arrival = now;
}

/* A datagram's verdict (protocol.decode, then the payload checks of LinkDevice.read):
 * 1 keep it, 0 ignore it, -1 corrupt. */
static int link_check(const uint8_t *d, Py_ssize_t n) {
    if (n < HEADER_SIZE + CRC_SIZE || d[0] != 'T' || d[1] != 'C' || d[2] != 1) return -1;
    Py_ssize_t length = get_u16(d + 16), end = HEADER_SIZE + length;
    if (n != end + CRC_SIZE || get_u32(d + end) != crc32_ieee(d, (size_t)end)) return -1;
    int type = d[3];
    if (type != T_SAMPLE && type != T_DEVICE_INFO) return 0;
    if (type == T_SAMPLE && length != SAMPLE_SIZE) return -1;
    return 1;
}

/* UdpTransport.receive then LinkDevice.read: drain the socket, then handle its valid frames
 * with one arrival time, s (returned). */
static double link_receive(Link *l) {
    uint8_t(*bufs)[MAX_FRAME] = (uint8_t(*)[MAX_FRAME])l->batch;
    struct mmsghdr msgs[BATCH];
    struct iovec iov[BATCH];
    struct sockaddr_in from[BATCH];
    int kept = 0;
    double now;
    for (;;) {
        for (int i = 0; i < BATCH; i++) {
            iov[i].iov_base = bufs[i];
            iov[i].iov_len = MAX_FRAME;
            memset(&msgs[i].msg_hdr, 0, sizeof msgs[i].msg_hdr);
            msgs[i].msg_hdr.msg_iov = &iov[i];
            msgs[i].msg_hdr.msg_iovlen = 1;
            msgs[i].msg_hdr.msg_name = &from[i];
            msgs[i].msg_hdr.msg_namelen = sizeof from[i];
        }
        /* one call takes every datagram queued (up to BATCH), without waiting */
        int got = recvmmsg(l->fd, msgs, BATCH, MSG_DONTWAIT, NULL);
        if (got < 0) {
            if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) break;
            if (errno == ECONNREFUSED) continue; /* ICMP port unreachable from a dead peer */
            if (!l->error[0])
                snprintf(l->error, sizeof l->error, "receiving failed (%s)", strerror(errno));
            break;
        }
        for (int m = 0; m < got; m++) {
            const uint8_t *buf = bufs[m];
            Py_ssize_t n = (Py_ssize_t)msgs[m].msg_len;
            int verdict = link_check(buf, n);
            if (verdict > 0 && buf[3] == T_DEVICE_INFO) { /* DeviceInfo.unpack's checks */
                const int8_t *d = (const int8_t *)buf + HEADER_SIZE + l->directions_at;
                if (get_u16(buf + 16) != l->info_size || (d[0] != 1 && d[0] != -1) ||
                    (d[1] != 1 && d[1] != -1) || (d[2] != 1 && d[2] != -1))
                    verdict = -1;
            }
            if (verdict < 0) {
                l->corrupt++;
                continue;
            }
            if (!l->has_peer || from[m].sin_addr.s_addr != l->peer.sin_addr.s_addr ||
                from[m].sin_port != l->peer.sin_port) {
                l->peer = from[m]; /* the device answers whoever commands it */
                l->has_peer = 1;
            }
            if (verdict == 0) continue;
            if (kept == SLOTS) { /* a backlog: handle what is kept, on with the rest */
                now = monotonic_s();
                for (int i = 0; i < kept; i++) link_frame(l, l->slots + (size_t)i * SLOT, now);
                kept = 0;
            }
            memcpy(l->slots + (size_t)kept++ * SLOT, buf, (size_t)n);
        }
        if (got < BATCH) break; /* the queue is empty */
    }
    now = monotonic_s(); /* after receiving: a frame's arrival is never before its sending */
    for (int i = 0; i < kept; i++) link_frame(l, l->slots + (size_t)i * SLOT, now);
    return now;
}

static void put_header(uint8_t *d, int type, uint32_t seq, uint64_t ts, uint16_t length) {
    d[0] = 'T';
    d[1] = 'C';
    d[2] = 1;
    d[3] = (uint8_t)type;
    memcpy(d + 4, &seq, 4);
    memcpy(d + 8, &ts, 8);
    memcpy(d + 16, &length, 2);
}

/* encode + UdpTransport.send: one frame to the peer (errors are the watchdog's business). */
static void link_send(Link *l, int type, const uint8_t *payload, uint16_t length) {
    uint8_t d[HEADER_SIZE + 256 + CRC_SIZE];
    l->seq_out++;
    put_header(d, type, (uint32_t)l->seq_out, (uint64_t)(monotonic_ns() / 1000), length);
    if (length) memcpy(d + HEADER_SIZE, payload, length);
    uint32_t crc = crc32_ieee(d, HEADER_SIZE + length);
    memcpy(d + HEADER_SIZE + length, &crc, 4);
    if (!l->has_peer) return;
    sendto(l->fd, d, HEADER_SIZE + length + CRC_SIZE, MSG_DONTWAIT, (struct sockaddr *)&l->peer,
           sizeof l->peer);
}

static void link_command(Link *l, const double t[3]) {
    uint8_t p[COMMAND_SIZE];
    p[0] = 0; /* CommandMode.TENSION */
    for (int i = 0; i < 3; i++) {
        float v = (float)t[i];
        memcpy(p + 1 + 4 * i, &v, 4);
    }
    link_send(l, T_COMMAND, p, COMMAND_SIZE);
}

/* ------------------------------------------------------------- Link for Python */

static void Link_dealloc(Link *self) {
    Py_XDECREF(self->infos);
    PyMem_Free(self->slots);
    PyMem_Free(self->batch);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Link(fd, peer_host, peer_port, max_gap, late_after_us, info_size, directions_at):
 * peer_host "" has no peer yet; DEVICE_INFO payloads have info_size bytes, with their three
 * directions at directions_at. */
static int Link_init(Link *self, PyObject *args, PyObject *Py_UNUSED(kwds)) {
    const char *host;
    int port;
    unsigned int max_gap;
    long long late_after;
    if (!PyArg_ParseTuple(args, "isiILnn", &self->fd, &host, &port, &max_gap, &late_after,
                          &self->info_size, &self->directions_at))
        return -1;
    if (self->info_size < 0 || self->directions_at < 0 || self->info_size > SLOT - 22 ||
        self->directions_at + 3 > self->info_size)
        return PyErr_SetString(PyExc_ValueError, "DEVICE_INFO layout out of range"), -1;
    if (self->slots) return PyErr_SetString(PyExc_RuntimeError, "link already set up"), -1;
    self->max_gap = max_gap;
    self->late_after_us = late_after;
    if (host[0]) {
        self->peer.sin_family = AF_INET;
        self->peer.sin_port = htons((uint16_t)port);
        if (inet_pton(AF_INET, host, &self->peer.sin_addr) != 1)
            return PyErr_Format(PyExc_ValueError, "peer %s is not an IPv4 address", host), -1;
        self->has_peer = 1;
    }
    self->infos = PyList_New(0);
    self->slots = PyMem_Malloc((size_t)SLOTS * SLOT);
    self->batch = PyMem_Malloc((size_t)BATCH * MAX_FRAME);
    if (!self->infos || !self->slots || !self->batch) return PyErr_NoMemory(), -1;
    return 0;
}

/* receive() -> (now_s, infos): drain the socket; infos are the accepted DEVICE_INFO payloads
 * since the last call (bytes). */
static PyObject *Link_receive(Link *self, PyObject *Py_UNUSED(ignored)) {
    double now = link_receive(self);
    PyObject *infos = self->infos;
    self->infos = PyList_New(0);
    if (!self->infos) return self->infos = infos, NULL;
    return Py_BuildValue("(dN)", now, infos);
}

/* sample() -> None or (t, seq, (c1, c2, c3), (a1, a2, a3), command_age_us, status, faults) */
static PyObject *Link_sample(Link *self, PyObject *Py_UNUSED(ignored)) {
    if (!self->has_sample) Py_RETURN_NONE;
    return Py_BuildValue("(dL(iii)(ddd)Lii)", self->t, self->sample_seq, self->counts[0],
                         self->counts[1], self->counts[2], self->applied[0], self->applied[1],
                         self->applied[2], self->command_age_us, self->status, self->faults);
}

static PyObject *Link_send(Link *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) return PyErr_Format(PyExc_TypeError, "send(type, payload) takes 2 arguments");
    int type = (int)PyLong_AsLong(args[0]);
    if (type == -1 && PyErr_Occurred()) return NULL;
    Py_buffer view;
    if (PyObject_GetBuffer(args[1], &view, PyBUF_SIMPLE) < 0) return NULL;
    if (view.len > 256) {
        PyBuffer_Release(&view);
        return PyErr_Format(PyExc_ValueError, "payload of %zd bytes is over 256", view.len);
    }
    link_send(self, type, view.buf, (uint16_t)view.len);
    PyBuffer_Release(&view);
    Py_RETURN_NONE;
}

static PyObject *Link_command(Link *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 3) return PyErr_Format(PyExc_TypeError, "command(t1, t2, t3) takes 3 floats");
    double t[3];
    for (int i = 0; i < 3; i++) {
        t[i] = PyFloat_AsDouble(args[i]);
        if (t[i] == -1.0 && PyErr_Occurred()) return NULL;
    }
    link_command(self, t);
    Py_RETURN_NONE;
}

static PyObject *Link_get_error(Link *self, void *Py_UNUSED(closure)) {
    return PyUnicode_FromString(self->error);
}

static PyMethodDef Link_methods[] = {
    {"receive", (PyCFunction)Link_receive, METH_NOARGS,
     "receive() -> (now_s, device_info_payloads): drain the socket."},
    {"sample", (PyCFunction)Link_sample, METH_NOARGS,
     "sample() -> the newest SAMPLE's fields, or None."},
    {"send", (PyCFunction)(void (*)(void))Link_send, METH_FASTCALL,
     "send(type, payload): one frame to the device."},
    {"command", (PyCFunction)(void (*)(void))Link_command, METH_FASTCALL,
     "command(t1, t2, t3): a COMMAND of tensions, N."},
    {NULL, NULL, 0, NULL},
};

static PyMemberDef Link_members[] = {
    {"received", T_LONGLONG, offsetof(Link, received), 0, "frames accepted"},
    {"lost", T_LONGLONG, offsetof(Link, lost), 0, NULL},
    {"duplicated", T_LONGLONG, offsetof(Link, duplicated), 0, NULL},
    {"reordered", T_LONGLONG, offsetof(Link, reordered), 0, NULL},
    {"late", T_LONGLONG, offsetof(Link, late), 0, NULL},
    {"corrupt", T_LONGLONG, offsetof(Link, corrupt), 0, NULL},
    {"jumped", T_LONGLONG, offsetof(Link, jumped), 0, NULL},
    {"seq_out", T_LONGLONG, offsetof(Link, seq_out), 0, "the host's frames sent so far"},
    {"last_arrival", T_DOUBLE, offsetof(Link, last_arrival), READONLY,
     "when the newest valid sample arrived, s (time.monotonic)"},
    {NULL, 0, 0, 0, NULL},
};

static PyGetSetDef Link_getset[] = {
    {"error", (getter)Link_get_error, NULL, "why receiving failed ('' while it works)", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject LinkType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "tchi_web.devices._servo.Link",
    .tp_doc = "The host side of protocol v1.1 on a UDP socket, compiled.",
    .tp_basicsize = sizeof(Link),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Link_init,
    .tp_dealloc = (destructor)Link_dealloc,
    .tp_methods = Link_methods,
    .tp_members = Link_members,
    .tp_getset = Link_getset,
};

/* ================================================================== the tick */

enum { K_MESH = 0, K_PLANE = 1, K_CORNER = 2 };
enum { L_FREE = 0, L_SURFACE = 1, L_SKIN = 2, L_TISSUE = 3, L_BONE = 4 };
enum { S_NEAREST = 0, S_CLAMP = 1, S_SCALE = 2 };
/* run()'s answer: bits of what Python still has to do */
enum { DONE = 0, PYTHON = 1, HELD = 2, SAFE = 4 };
/* the row Python reads after run() */
enum {
    ROW_T = 0,
    ROW_X = 1,
    ROW_PROXY = 4,
    ROW_DESIRED = 7,
    ROW_RENDERED = 10,
    ROW_TENSIONS = 13,
    ROW_FEASIBLE = 16,
    ROW_IN_CONTACT = 17,
    ROW_DEPTH = 18,
    ROW_OBJECT = 19,
    ROW_LAYER = 20,
    ROW_SATURATED = 21,
    ROW_LENGTHS = 22,
    ROW_GAIN = 25,
    ROW_SEQ = 26,
    ROW_CONTACT_N = 27,
    ROW_SIZE = 28
};

typedef struct {
    double centre[3], radius, factor, spring, maxwell, shift, normal[3];
} Reg;

typedef struct {
    double n[3], offset, c[8], max_force, damping;
    int nc;
} Wall;

typedef struct {
    int kind;
    Wall wall[2];
    PyObject *kernel;
    const double *fd;
    const int64_t *fv;
    Py_ssize_t nf;
    double k, b, mu_s, mu_d, max_force;
    int shading, tissue;
    double *corner;   /* (F, 3, 3) corner normals */
    uint8_t *creased; /* (F, 3) */
    double ks, nl, kb, margin, skin_layer;
    double *bone; /* (V,) bone depth, m */
    Py_ssize_t nv;
    Reg *reg;
    int n_reg, n_shifted, n_viscous;
    /* the proxy's state (ProxyMesh: proxy, faces, stuck, arm_m, _dt) */
    double proxy[3], arm, dt;
    int64_t faces[4];
    int n_faces, stuck;
} Obj;

typedef struct {
    double force[3], proxy[3], depth;
    int in_contact, layer;
    int64_t face;
} Hit;

typedef struct {
    double singular, position_limit, fk_rounding, force_limit, well_det, eps, on_edge, lift,
        relax, contains, on_face;
} Consts;

typedef struct {
    PyObject_HEAD
    Link *link;
    Py_buffer row_view;
    double *row;
    Consts c;
    int patterns[26][3];
    /* configure() */
    double lx, lz, home[3], per_count, t_min, t_max, yc, ys, origin[3];
    int dirs[3], strategy, identity, realtime;
    double period, ramp_s, ramp_below, resume_s, stale_s, lost_after_s;
    /* the loop's ramp and the pipeline's last step */
    double gain, resume_to, prev_t, prev_x[3], last_x[3];
    int armed, has_prev, has_last_x;
    Obj *objs;
    int n_objs;
} Tick;

typedef struct {
    double x, y, z;
} P3;

static inline double dot3(const double a[3], const double b[3]) {
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
}

/* ------------------------------------------------------------ Region (render.py) */

static double reg_weight(const Reg *r, const double q[3]) {
    double dx = q[0] - r->centre[0], dy = q[1] - r->centre[1], dz = q[2] - r->centre[2];
    double d = sqrt(dx * dx + dy * dy + dz * dz) / r->radius;
    return d >= 1.0 ? 0.0 : 0.5 * (1.0 + cos(M_PI * d));
}

static void reg_gradient(const Reg *r, const double q[3], double g[3]) {
    double dx = q[0] - r->centre[0], dy = q[1] - r->centre[1], dz = q[2] - r->centre[2];
    double d = sqrt(dx * dx + dy * dy + dz * dz);
    if (d <= 0.0 || d >= r->radius) {
        g[0] = g[1] = g[2] = 0.0;
        return;
    }
    double s = -M_PI / (2.0 * r->radius) * sin(M_PI * d / r->radius) / d;
    g[0] = s * dx;
    g[1] = s * dy;
    g[2] = s * dz;
}

/* ProxyMesh._shift */
static void mesh_shift(const Obj *o, const double q[3], double s[3]) {
    s[0] = s[1] = s[2] = 0.0;
    for (int i = 0; i < o->n_reg; i++) {
        const Reg *r = &o->reg[i];
        if (r->shift == 0.0) continue;
        double a = r->shift * reg_weight(r, q);
        s[0] = s[0] + a * r->normal[0];
        s[1] = s[1] + a * r->normal[1];
        s[2] = s[2] + a * r->normal[2];
    }
}

/* ProxyMesh._bent */
static void mesh_bent(const Obj *o, double n[3], const double q[3]) {
    double nx = n[0], ny = n[1], nz = n[2], g[3];
    for (int i = 0; i < o->n_reg; i++) {
        const Reg *r = &o->reg[i];
        if (r->shift == 0.0) continue;
        reg_gradient(r, q, g);
        double along = g[0] * n[0] + g[1] * n[1] + g[2] * n[2];
        nx -= r->shift * (g[0] - along * n[0]);
        ny -= r->shift * (g[1] - along * n[1]);
        nz -= r->shift * (g[2] - along * n[2]);
    }
    double norm = sqrt(nx * nx + ny * ny + nz * nz);
    n[0] = nx / norm;
    n[1] = ny / norm;
    n[2] = nz / norm;
}

/* ------------------------------------------------------------ ProxyMesh (render.py) */

static inline const double *face_row(const Obj *o, int64_t face) { return o->fd + 12 * face; }

static void mesh_bary(const Obj *o, int64_t face, const double q[3], double w[3]) {
    const double *f = face_row(o, face);
    double u = f[4] * q[0] + f[5] * q[1] + f[6] * q[2] - f[7];
    double v = f[8] * q[0] + f[9] * q[1] + f[10] * q[2] - f[11];
    w[0] = 1.0 - u - v;
    w[1] = u;
    w[2] = v;
}

/* MeshIndex.contains */
static int mesh_contains(const Tick *t, const Obj *o, int64_t face, const double q[3]) {
    double w[3];
    mesh_bary(o, face, q, w);
    double tol = t->c.contains;
    return w[1] >= -tol && w[2] >= -tol && w[1] + w[2] <= 1.0 + tol;
}

/* ProxyMesh._weights */
static void mesh_weights(const Obj *o, int64_t face, const double q[3], double w[3]) {
    mesh_bary(o, face, q, w);
    for (int i = 0; i < 3; i++) w[i] = w[i] > 0.0 ? w[i] : 0.0;
    double total = w[0] + w[1] + w[2];
    if (total == 0.0) total = 1.0;
    w[0] /= total;
    w[1] /= total;
    w[2] /= total;
}

/* ProxyMesh._normal_force and Tissue.force */
static double mesh_normal_force(const Obj *o, double depth, int64_t face, const double w[3],
                                const double goal[3], int *layer) {
    if (!o->tissue) {
        *layer = L_SURFACE;
        double f = o->k * depth;
        return f < o->max_force ? f : o->max_force;
    }
    const int64_t *v = o->fv + 3 * face;
    double h = w[0] * o->bone[v[0]] + w[1] * o->bone[v[1]] + w[2] * o->bone[v[2]];
    double factor = 1.0, spring = 1.0;
    for (int i = 0; i < o->n_reg; i++) {
        const Reg *r = &o->reg[i];
        double weight = reg_weight(r, goal);
        if (weight > 0.0) {
            factor *= 1.0 + (r->factor - 1.0) * weight;
            spring *= 1.0 + (r->spring - 1.0) * weight;
        }
    }
    double onset = h - o->margin;
    double remaining = h - depth > o->margin ? h - depth : o->margin;
    double soft = factor * o->ks * depth * (1.0 + o->nl * depth / remaining);
    double force;
    if (depth > onset) {
        force = soft + o->kb * (depth - onset);
        *layer = L_BONE;
    } else {
        force = soft;
        *layer = depth < o->skin_layer ? L_SKIN : L_TISSUE;
    }
    force = spring * force;
    return force < o->max_force ? force : o->max_force;
}

/* ProxyMesh._shaded_normal */
static void mesh_shaded(const Tick *t, const Obj *o, int64_t face, const double w[3],
                        const double n[3], double out[3]) {
    out[0] = n[0];
    out[1] = n[1];
    out[2] = n[2];
    if (o->n_faces != 1) return;
    const uint8_t *cr = o->creased + 3 * face;
    for (int k = 0; k < 3; k++)
        if (w[k] <= t->c.on_edge && cr[k]) return;
    const double *a = o->corner + 9 * face, *b = a + 3, *c = a + 6;
    double nx = w[0] * a[0] + w[1] * b[0] + w[2] * c[0];
    double ny = w[0] * a[1] + w[1] * b[1] + w[2] * c[1];
    double nz = w[0] * a[2] + w[1] * b[2] + w[2] * c[2];
    double norm = sqrt(nx * nx + ny * ny + nz * nz);
    if (norm < 1e-12) {
        const double *f = face_row(o, face);
        out[0] = f[0];
        out[1] = f[1];
        out[2] = f[2];
        return;
    }
    out[0] = nx / norm;
    out[1] = ny / norm;
    out[2] = nz / norm;
}

/* ProxyMesh._contact */
static void mesh_contact(const Tick *t, Obj *o, const double x[3], const double v[3],
                         const double proxy[3], const double goal[3], const double n[3],
                         double depth, int64_t face, const double w[3], double normal_force,
                         int layer, Hit *hit) {
    (void)x;
    double ns[3];
    if (o->shading)
        mesh_shaded(t, o, face, w, n, ns);
    else
        ns[0] = n[0], ns[1] = n[1], ns[2] = n[2];
    if (o->n_shifted) mesh_bent(o, ns, goal);
    double vn = v[0] * n[0] + v[1] * n[1] + v[2] * n[2];
    if (o->n_viscous) {
        double k_arm = 0.0;
        for (int i = 0; i < o->n_reg; i++)
            if (o->reg[i].maxwell > 0.0) k_arm += o->reg[i].maxwell * reg_weight(&o->reg[i], goal);
        double a = o->dt / t->c.relax;
        o->arm = (o->arm + a * depth) / (1.0 + a);
        double arm = k_arm * (depth - o->arm);
        double f = normal_force + arm;
        f = f > 0.0 ? f : 0.0;
        normal_force = f < o->max_force ? f : o->max_force;
    }
    double magnitude = normal_force - o->b * vn;
    magnitude = magnitude > 0.0 ? magnitude : 0.0;
    double k = o->k;
    double tx = proxy[0] - goal[0], ty = proxy[1] - goal[1], tz = proxy[2] - goal[2];
    hit->force[0] = magnitude * ns[0] + k * tx;
    hit->force[1] = magnitude * ns[1] + k * ty;
    hit->force[2] = magnitude * ns[2] + k * tz;
    for (int i = 0; i < 3; i++) {
        hit->proxy[i] = proxy[i];
        o->proxy[i] = proxy[i] + t->c.lift * n[i];
    }
    hit->in_contact = 1;
    hit->depth = depth;
    hit->layer = layer;
    hit->face = face;
}

static void hit_free(Hit *hit, const double x[3]) {
    hit->force[0] = hit->force[1] = hit->force[2] = 0.0;
    hit->proxy[0] = x[0];
    hit->proxy[1] = x[1];
    hit->proxy[2] = x[2];
    hit->in_contact = 0;
    hit->depth = 0.0;
    hit->layer = L_FREE;
    hit->face = -1;
}

/* ProxyMesh._hold: 1 with the contact, 0 when x left the static friction cone */
static int mesh_hold(const Tick *t, Obj *o, const double x[3], const double v[3], Hit *hit) {
    int64_t face = o->faces[o->n_faces - 1];
    const double *f = face_row(o, face);
    double n[3] = {f[0], f[1], f[2]};
    double dist = n[0] * x[0] + n[1] * x[1] + n[2] * x[2] - f[3];
    if (dist >= 0.0) return 0;
    const double *p = o->proxy;
    double off = n[0] * p[0] + n[1] * p[1] + n[2] * p[2] - f[3];
    double anchor[3] = {p[0] - off * n[0], p[1] - off * n[1], p[2] - off * n[2]};
    if (!mesh_contains(t, o, face, anchor)) {
        o->stuck = 0;
        return 0;
    }
    double foot[3] = {x[0] - dist * n[0], x[1] - dist * n[1], x[2] - dist * n[2]};
    double dx = anchor[0] - foot[0], dy = anchor[1] - foot[1], dz = anchor[2] - foot[2];
    double stretch = sqrt(dx * dx + dy * dy + dz * dz);
    double w[3];
    mesh_weights(o, face, anchor, w);
    int layer;
    double normal_force = mesh_normal_force(o, -dist, face, w, anchor, &layer);
    if (o->k * stretch > o->mu_s * normal_force) {
        o->stuck = 0;
        return 0;
    }
    mesh_contact(t, o, x, v, anchor, foot, n, -dist, face, w, normal_force, layer, hit);
    return 1;
}

/* ProxyMesh._drag */
static void mesh_drag(const Tick *t, Obj *o, const double goal[3], int64_t face,
                      double normal_force, double out[3]) {
    const double *f = face_row(o, face);
    const double *p = o->proxy;
    double off = f[0] * p[0] + f[1] * p[1] + f[2] * p[2] - f[3];
    double ps[3] = {p[0] - off * f[0], p[1] - off * f[1], p[2] - off * f[2]};
    out[0] = goal[0];
    out[1] = goal[1];
    out[2] = goal[2];
    if (!mesh_contains(t, o, face, ps)) {
        o->stuck = 0;
        return;
    }
    double tx = ps[0] - goal[0], ty = ps[1] - goal[1], tz = ps[2] - goal[2];
    double stretch = sqrt(tx * tx + ty * ty + tz * tz);
    double reach = o->mu_d * normal_force / o->k;
    if (stretch <= reach) {
        o->stuck = 1;
        out[0] = ps[0];
        out[1] = ps[1];
        out[2] = ps[2];
        return;
    }
    o->stuck = 0;
    double scale = reach / stretch;
    out[0] = goal[0] + scale * tx;
    out[1] = goal[1] + scale * ty;
    out[2] = goal[2] + scale * tz;
}

static void mesh_reset(Obj *o, const double x[3]) {
    for (int i = 0; i < 3; i++) o->proxy[i] = x[i];
    o->n_faces = 0;
    o->stuck = 0;
    o->arm = 0.0;
    o->dt = 0.0;
}

/* ProxyMesh._step */
static void mesh_step_plain(const Tick *t, Obj *o, const double x[3], const double v[3],
                            Hit *hit) {
    if (isnan(o->proxy[0])) mesh_reset(o, x);
    if (o->stuck && o->n_faces && o->mu_s > 0.0 && mesh_hold(t, o, x, v, hit)) return;
    int was_free = o->n_faces == 0;
    double goal[3];
    int64_t faces[4];
    int n = 0;
    proxy_api->constrain(o->kernel, o->proxy, x, goal, faces, &n);
    o->n_faces = n;
    for (int i = 0; i < n; i++) o->faces[i] = faces[i];
    double dx = goal[0] - x[0], dy = goal[1] - x[1], dz = goal[2] - x[2];
    double depth = sqrt(dx * dx + dy * dy + dz * dz);
    if (!n || depth < t->c.eps) {
        for (int i = 0; i < 3; i++) o->proxy[i] = goal[i];
        o->stuck = n > 0;
        if (!n) {
            hit_free(hit, x);
        } else {
            hit_free(hit, goal);
            hit->face = faces[n - 1];
        }
        return;
    }
    int64_t face = faces[n - 1];
    double nrm[3] = {dx / depth, dy / depth, dz / depth}, w[3], proxy[3];
    mesh_weights(o, face, goal, w);
    int layer;
    double normal_force = mesh_normal_force(o, depth, face, w, goal, &layer);
    proxy[0] = goal[0];
    proxy[1] = goal[1];
    proxy[2] = goal[2];
    if (was_free)
        o->stuck = 1;
    else if (n == 1 && o->mu_s > 0.0)
        mesh_drag(t, o, goal, face, normal_force, proxy);
    else
        o->stuck = 0;
    mesh_contact(t, o, x, v, proxy, goal, nrm, depth, face, w, normal_force, layer, hit);
}

/* ProxyMesh.step */
static void mesh_step(const Tick *t, Obj *o, const double x[3], const double v[3], double dt,
                      Hit *hit) {
    o->dt = dt;
    if (o->n_shifted) { /* ProxyMesh._step_shifted */
        double d[3], xs[3], e[3];
        mesh_shift(o, x, d);
        xs[0] = x[0] - d[0];
        xs[1] = x[1] - d[1];
        xs[2] = x[2] - d[2];
        mesh_step_plain(t, o, xs, v, hit);
        if (!hit->in_contact && hit->face < 0) {
            hit_free(hit, x);
        } else {
            mesh_shift(o, hit->proxy, e);
            for (int i = 0; i < 3; i++) hit->proxy[i] += e[i];
        }
    } else {
        mesh_step_plain(t, o, x, v, hit);
    }
    if (o->n_viscous && !hit->in_contact) o->arm /= 1.0 + dt / t->c.relax;
}

/* ------------------------------------------------------------ PlaneWall, Corner */

static double ramp_force(const Wall *w, double depth) {
    double force = 0.0, power = depth;
    for (int i = 0; i < w->nc; i++) {
        force += w->c[i] * power;
        power *= depth;
    }
    return force < w->max_force ? force : w->max_force;
}

static void wall_step(const Wall *w, const double x[3], const double v[3], Hit *hit) {
    const double *n = w->n;
    double depth = w->offset - (n[0] * x[0] + n[1] * x[1] + n[2] * x[2]);
    if (depth <= 0.0) {
        hit_free(hit, x);
        return;
    }
    double vn = v[0] * n[0] + v[1] * n[1] + v[2] * n[2];
    double magnitude = ramp_force(w, depth) - w->damping * vn;
    magnitude = magnitude > 0.0 ? magnitude : 0.0;
    for (int i = 0; i < 3; i++) {
        hit->force[i] = magnitude * n[i];
        hit->proxy[i] = x[i] + depth * n[i];
    }
    hit->in_contact = 1;
    hit->depth = depth;
    hit->layer = L_SURFACE;
    hit->face = -1;
}

/* render._project_half_spaces for two planes */
static int two_feasible(const Tick *t, const Wall *w, const double q[3]) {
    for (int i = 0; i < 2; i++)
        if (!(dot3(w[i].n, q) >= w[i].offset - t->c.on_face)) return 0;
    return 1;
}

static void project_two(const Tick *t, const Wall *w, const double x[3], double out[3]) {
    out[0] = x[0];
    out[1] = x[1];
    out[2] = x[2];
    if (two_feasible(t, w, x)) return;
    for (int i = 0; i < 2; i++) {
        const double *n = w[i].n;
        double r = w[i].offset - (n[0] * x[0] + n[1] * x[1] + n[2] * x[2]);
        if (r > 0.0) {
            double q[3] = {x[0] + r * n[0], x[1] + r * n[1], x[2] + r * n[2]};
            if (two_feasible(t, w, q)) {
                out[0] = q[0];
                out[1] = q[1];
                out[2] = q[2];
                return;
            }
        }
    }
    const double *n1 = w[0].n, *n2 = w[1].n;
    double r0 = w[0].offset - (n1[0] * x[0] + n1[1] * x[1] + n1[2] * x[2]);
    double r1 = w[1].offset - (n2[0] * x[0] + n2[1] * x[1] + n2[2] * x[2]);
    double c = n1[0] * n2[0] + n1[1] * n2[1] + n1[2] * n2[2];
    double det = 1.0 - c * c;
    if (det < 1e-10) return;
    double a1 = (r0 - c * r1) / det, a2 = (r1 - c * r0) / det;
    double q[3] = {x[0] + a1 * n1[0] + a2 * n2[0], x[1] + a1 * n1[1] + a2 * n2[1],
                   x[2] + a1 * n1[2] + a2 * n2[2]};
    if (two_feasible(t, w, q)) {
        out[0] = q[0];
        out[1] = q[1];
        out[2] = q[2];
    }
}

static void corner_step(const Tick *t, const Obj *o, const double x[3], const double v[3],
                        Hit *hit) {
    Hit a, b;
    wall_step(&o->wall[0], x, v, &a);
    wall_step(&o->wall[1], x, v, &b);
    if (!a.in_contact && !b.in_contact) {
        hit_free(hit, x);
        return;
    }
    for (int i = 0; i < 3; i++) hit->force[i] = a.force[i] + b.force[i];
    project_two(t, o->wall, x, hit->proxy);
    double dx = hit->proxy[0] - x[0], dy = hit->proxy[1] - x[1], dz = hit->proxy[2] - x[2];
    hit->depth = sqrt(dx * dx + dy * dy + dz * dz);
    hit->in_contact = 1;
    hit->layer = L_SURFACE;
    hit->face = -1;
}

/* ------------------------------------------------------------ the force map (mapping.py) */

/* _candidate: least-squares tensions with the pattern's cables at their bounds; 0 if a free
 * one leaves the box. */
static int candidate(const double u[9], const double f[3], const int pattern[3], double lo,
                     double hi, double tol, double t[3]) {
    double bounds[2] = {lo, hi};
    const double *cols[3] = {u, u + 3, u + 6};
    double r[3] = {f[0], f[1], f[2]};
    int free_[3], nfree = 0;
    for (int i = 0; i < 3; i++) {
        t[i] = pattern[i] >= 0 ? bounds[pattern[i]] : 0.0;
        if (pattern[i] >= 0) {
            const double *c = cols[i];
            r[0] -= t[i] * c[0];
            r[1] -= t[i] * c[1];
            r[2] -= t[i] * c[2];
        } else {
            free_[nfree++] = i;
        }
    }
    if (nfree == 1) {
        const double *a = cols[free_[0]];
        t[free_[0]] = a[0] * r[0] + a[1] * r[1] + a[2] * r[2];
    } else if (nfree == 2) {
        int i = free_[0], j = free_[1];
        const double *q = cols[i], *c2 = cols[j];
        double d = q[0] * c2[0] + q[1] * c2[1] + q[2] * c2[2];
        double w[3] = {c2[0] - d * q[0], c2[1] - d * q[1], c2[2] - d * q[2]};
        double ww = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
        if (ww <= 1e-30) return 0;
        double tj = (w[0] * r[0] + w[1] * r[1] + w[2] * r[2]) / ww;
        double ti = q[0] * (r[0] - tj * c2[0]) + q[1] * (r[1] - tj * c2[1]) +
                    q[2] * (r[2] - tj * c2[2]);
        t[i] = ti;
        t[j] = tj;
    }
    for (int k = 0; k < nfree; k++) {
        double v = t[free_[k]];
        if (!(lo - tol <= v && v <= hi + tol)) return 0;
    }
    return 1;
}

static void residual(const double u[9], const double f[3], const double t[3], double r[3]) {
    r[0] = u[0] * t[0] + u[3] * t[1] + u[6] * t[2] - f[0];
    r[1] = u[1] * t[0] + u[4] * t[1] + u[7] * t[2] - f[1];
    r[2] = u[2] * t[0] + u[5] * t[1] + u[8] * t[2] - f[2];
}

static int is_kkt(const double u[9], const int pattern[3], const double r[3], double tol) {
    for (int i = 0; i < 3; i++) {
        int side = pattern[i];
        if (side < 0) continue;
        double grad = u[3 * i] * r[0] + u[3 * i + 1] * r[1] + u[3 * i + 2] * r[2];
        if (side == 0 ? grad < -tol : grad > tol) return 0;
    }
    return 1;
}

/* _nearest: argmin |A t - f| over the box, t0 = A^-1 f outside it */
static void nearest(const Tick *tk, const double u[9], const double t0[3], const double f[3],
                    double lo, double hi, double out[3]) {
    double tol = 1e-12 * (1.0 + fabs(f[0]) + fabs(f[1]) + fabs(f[2]) + hi);
    const double *a = u, *b = u + 3, *c = u + 6;
    double det = a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0]) +
                 a[2] * (b[0] * c[1] - b[1] * c[0]);
    double t[3], r[3];
    if (fabs(det) > tk->c.well_det) {
        int guess[3];
        for (int i = 0; i < 3; i++) guess[i] = t0[i] < lo ? 0 : t0[i] > hi ? 1 : -1;
        for (int p = -1; p < 26; p++) {
            const int *pattern = p < 0 ? guess : tk->patterns[p];
            if (candidate(u, f, pattern, lo, hi, tol, t)) {
                residual(u, f, t, r);
                if (is_kkt(u, pattern, r, tol)) {
                    out[0] = t[0];
                    out[1] = t[1];
                    out[2] = t[2];
                    return;
                }
            }
        }
    }
    double best[3] = {0, 0, 0}, fallback[3] = {0, 0, 0}, best_kkt = INFINITY,
           best_any = INFINITY;
    int has_best = 0, has_fallback = 0;
    double det_abs = fabs(det) > 1e-300 ? fabs(det) : 1e-300;
    for (int p = 0; p < 26; p++) {
        if (!candidate(u, f, tk->patterns[p], lo, hi, tol, t)) continue;
        residual(u, f, t, r);
        double phi = r[0] * r[0] + r[1] * r[1] + r[2] * r[2];
        if (is_kkt(u, tk->patterns[p], r, tol * (1.0 + 1.0 / det_abs))) {
            if (phi < best_kkt) {
                memcpy(best, t, sizeof best);
                best_kkt = phi;
                has_best = 1;
            }
        } else if (phi < best_any) {
            memcpy(fallback, t, sizeof fallback);
            best_any = phi;
            has_fallback = 1;
        }
    }
    if (!has_best || (has_fallback && best_any < best_kkt)) memcpy(best, fallback, sizeof best);
    memcpy(out, best, sizeof best);
}

static void scale_box(const double t0[3], double lo, double hi, double out[3]) {
    double s = 1.0;
    for (int i = 0; i < 3; i++) {
        double d = t0[i] - lo;
        if (d < 0.0) {
            out[0] = out[1] = out[2] = lo;
            return;
        }
        if (d > 0.0) {
            double q = (hi - lo) / d;
            s = q < s ? q : s;
        }
    }
    for (int i = 0; i < 3; i++) out[i] = lo + s * (t0[i] - lo);
}

static inline double clampd(double v, double lo, double hi) {
    double m = v > lo ? v : lo;
    return m < hi ? m : hi;
}

/* map_force_floats (eqs. 6-20): 0 on the base plane (SingularPoseError), else 1 with the
 * force (N), the tensions (N) and the saturated cables (bits 1, 2, 4). */
static int map_force(const Tick *tk, const double p[3], const double fin[3], double force[3],
                     double tensions[3], int *saturated, int *feasible) {
    double x = p[0], y = p[1], z = p[2];
    if (fabs(y) < tk->c.singular) return 0;
    double lx = tk->lx, lz = tk->lz;
    double d1x = -lx - x, d3z = -lz - z, r2 = y * y;
    double L1 = sqrt(d1x * d1x + r2 + z * z);
    double L2 = sqrt(x * x + r2 + z * z);
    double L3 = sqrt(x * x + r2 + d3z * d3z);
    double u[9] = {d1x / L1, -y / L1, -z / L1, -x / L2, -y / L2, -z / L2, -x / L3, -y / L3,
                   d3z / L3};
    double norm = hypot(hypot(fin[0], fin[1]), fin[2]);
    double shrink = norm <= tk->c.force_limit ? 1.0 : tk->c.force_limit / norm;
    double f[3] = {fin[0] * shrink, fin[1] * shrink, fin[2] * shrink};
    double fx = f[0], fy = f[1], fz = f[2];
    double t0[3] = {L1 * (-fx + x * fy / y) / lx,
                    L2 * (fx / lx - (lz * x + lx * z + lx * lz) * fy / (lx * lz * y) + fz / lz),
                    L3 * (z * fy / y - fz) / lz};
    double lo = tk->t_min, hi = tk->t_max, t[3];
    *feasible = lo <= t0[0] && t0[0] <= hi && lo <= t0[1] && t0[1] <= hi && lo <= t0[2] &&
                t0[2] <= hi;
    if (*feasible) {
        memcpy(t, t0, sizeof t);
    } else {
        if (tk->strategy == S_NEAREST)
            nearest(tk, u, t0, f, lo, hi, t);
        else if (tk->strategy == S_CLAMP)
            memcpy(t, t0, sizeof t);
        else
            scale_box(t0, lo, hi, t);
        for (int i = 0; i < 3; i++) t[i] = clampd(t[i], lo, hi);
    }
    force[0] = u[0] * t[0] + u[3] * t[1] + u[6] * t[2];
    force[1] = u[1] * t[0] + u[4] * t[1] + u[7] * t[2];
    force[2] = u[2] * t[0] + u[5] * t[1] + u[8] * t[2];
    *saturated = 0;
    for (int i = 0; i < 3; i++) {
        if (t[i] <= lo || t[i] >= hi) *saturated |= 1 << i;
        tensions[i] = t[i];
    }
    return 1;
}

/* ------------------------------------------------------------ one tick (servo.py) */

static void to_device(const Tick *tk, const double v[3], double out[3]) {
    out[0] = tk->yc * v[0] - tk->ys * v[2];
    out[1] = v[1];
    out[2] = tk->ys * v[0] + tk->yc * v[2];
}
static void to_world(const Tick *tk, const double v[3], double out[3]) {
    out[0] = tk->yc * v[0] + tk->ys * v[2];
    out[1] = v[1];
    out[2] = -tk->ys * v[0] + tk->yc * v[2];
}

/* ServoLoop._ramp */
static double loop_ramp(Tick *tk, double magnitude) {
    if (tk->resume_to > 0.0) {
        double step = tk->resume_to * tk->period / tk->resume_s;
        tk->gain = tk->resume_to < tk->gain + step ? tk->resume_to : tk->gain + step;
        if (tk->gain >= tk->resume_to) tk->resume_to = 0.0;
        return tk->gain;
    }
    if (!tk->armed) {
        if (magnitude > tk->ramp_below) return 0.0;
        tk->armed = 1;
    }
    double g = tk->gain + tk->period / tk->ramp_s;
    tk->gain = g < 1.0 ? g : 1.0;
    return tk->gain;
}

/* HapticPipeline.contact: every object's contact; the deepest's index (-1 none) */
static int pipeline_contact(Tick *tk, double t, const double x[3], double force[3], Hit *deepest) {
    double v[3] = {0.0, 0.0, 0.0}, dt = 0.0;
    if (tk->has_prev && t > tk->prev_t) {
        dt = t - tk->prev_t;
        for (int i = 0; i < 3; i++) v[i] = (x[i] - tk->prev_x[i]) / dt;
    }
    tk->has_prev = 1;
    tk->prev_t = t;
    memcpy(tk->prev_x, x, sizeof tk->prev_x);
    force[0] = force[1] = force[2] = 0.0;
    int which = -1;
    for (int i = 0; i < tk->n_objs; i++) {
        Obj *o = &tk->objs[i];
        Hit hit;
        if (o->kind == K_MESH)
            mesh_step(tk, o, x, v, dt, &hit);
        else if (o->kind == K_PLANE)
            wall_step(&o->wall[0], x, v, &hit);
        else
            corner_step(tk, o, x, v, &hit);
        if (hit.in_contact) {
            force[0] += hit.force[0];
            force[1] += hit.force[1];
            force[2] += hit.force[2];
            if (which < 0 || hit.depth > deepest->depth) {
                *deepest = hit;
                which = i;
            }
        }
    }
    return which;
}

static int render(Tick *tk, double t, const double x[3], const double at[3],
                  const double desired[3], double gain, int which, const Hit *deep);

/* ServoLoop.tick's healthy path; the bits of what is left to Python (see the enum). */
static int tick_run(Tick *tk, double t) {
    Link *l = tk->link;
    double now = link_receive(l);
    if (l->error[0] || PyList_GET_SIZE(l->infos) || !l->has_sample) return PYTHON;
    if (now - l->last_arrival > tk->lost_after_s) return PYTHON;
    if (tk->realtime && monotonic_s() - l->t > tk->stale_s) return PYTHON;
    if (l->faults) return PYTHON;
    double L[3];
    for (int i = 0; i < 3; i++)
        L[i] = tk->home[i] + (double)((long long)tk->dirs[i] * l->counts[i]) * tk->per_count;
    /* eq. (4), the +y branch (_forward_kinematics_1) */
    if (!(isfinite(L[0]) && isfinite(L[1]) && isfinite(L[2])) || L[0] < 0.0 || L[1] < 0.0 ||
        L[2] < 0.0)
        return PYTHON;
    double lx = tk->lx, lz = tk->lz, sq2 = L[1] * L[1];
    double p[3];
    p[0] = (L[0] * L[0] - sq2 - lx * lx) / (2.0 * lx);
    p[2] = (L[2] * L[2] - sq2 - lz * lz) / (2.0 * lz);
    double y2 = sq2 - p[0] * p[0] - p[2] * p[2];
    if (y2 < 0.0) {
        if (y2 < -tk->c.fk_rounding * (sq2 > 1.0 ? sq2 : 1.0)) return PYTHON;
        y2 = 0.0;
    }
    p[1] = sqrt(y2);
    double x[3], at[3];
    if (tk->identity) {
        memcpy(x, p, sizeof x);
        memcpy(at, p, sizeof at);
    } else {
        to_world(tk, p, x);
        for (int i = 0; i < 3; i++) x[i] += tk->origin[i];
        double d[3] = {x[0] - tk->origin[0], x[1] - tk->origin[1], x[2] - tk->origin[2]};
        to_device(tk, d, at);
    }
    double lim = tk->c.position_limit;
    for (int i = 0; i < 3; i++)
        if (!(-lim <= at[i] && at[i] <= lim)) return PYTHON; /* map_force_floats raises */
    double desired[3];
    Hit deep;
    int which = pipeline_contact(tk, t, x, desired, &deep);
    double contact_n =
        sqrt(desired[0] * desired[0] + desired[1] * desired[1] + desired[2] * desired[2]);
    memcpy(tk->last_x, x, sizeof tk->last_x);
    tk->has_last_x = 1;
    double gain = loop_ramp(tk, contact_n);
    int left = tk->armed ? DONE : HELD;
    double *row = tk->row;
    row[ROW_LENGTHS] = L[0];
    row[ROW_LENGTHS + 1] = L[1];
    row[ROW_LENGTHS + 2] = L[2];
    row[ROW_SEQ] = (double)l->sample_seq;
    if (!render(tk, t, x, at, desired, gain, which, &deep)) return left | SAFE;
    link_command(l, row + ROW_TENSIONS);
    return left;
}

/* render_force: the map of gain x desired (N) at x (world, m; ``at`` in the device's frame)
 * into the row, tensions clamped to the limits; 0 on the base plane (nothing to render). */
static int render(Tick *tk, double t, const double x[3], const double at[3],
                  const double desired[3], double gain, int which, const Hit *deep) {
    double *row = tk->row;
    row[ROW_T] = t;
    for (int i = 0; i < 3; i++) {
        row[ROW_X + i] = x[i];
        row[ROW_PROXY + i] = which >= 0 ? deep->proxy[i] : x[i];
        row[ROW_DESIRED + i] = desired[i];
    }
    row[ROW_IN_CONTACT] = which >= 0;
    row[ROW_DEPTH] = which >= 0 ? deep->depth : 0.0;
    row[ROW_OBJECT] = which;
    row[ROW_LAYER] = which >= 0 ? deep->layer : L_FREE;
    row[ROW_GAIN] = gain;
    row[ROW_CONTACT_N] =
        sqrt(desired[0] * desired[0] + desired[1] * desired[1] + desired[2] * desired[2]);
    double asked[3] = {gain * desired[0], gain * desired[1], gain * desired[2]}, asked_dev[3];
    if (tk->identity)
        memcpy(asked_dev, asked, sizeof asked);
    else
        to_device(tk, asked, asked_dev);
    double r[3], tens[3];
    int saturated, feasible;
    if (!(isfinite(asked_dev[0]) && isfinite(asked_dev[1]) && isfinite(asked_dev[2])) ||
        !map_force(tk, at, asked_dev, r, tens, &saturated, &feasible)) {
        for (int i = 0; i < 3; i++) { /* HapticPipeline.map's answer on the base plane */
            row[ROW_RENDERED + i] = 0.0;
            row[ROW_TENSIONS + i] = tk->t_min;
            row[ROW_PROXY + i] = x[i];
        }
        row[ROW_DEPTH] = 0.0;
        row[ROW_OBJECT] = -1;
        row[ROW_LAYER] = L_FREE;
        row[ROW_FEASIBLE] = 0;
        row[ROW_SATURATED] = 7;
        return 0;
    }
    if (!tk->identity) {
        double w[3];
        to_world(tk, r, w);
        memcpy(r, w, sizeof r);
    }
    for (int i = 0; i < 3; i++) {
        row[ROW_RENDERED + i] = r[i];
        row[ROW_TENSIONS + i] = clampd(tens[i], tk->t_min, tk->t_max);
    }
    row[ROW_FEASIBLE] = feasible;
    row[ROW_SATURATED] = saturated;
    return 1;
}

/* HapticPipeline.step: every object's contact at x (world, m) at t (s), mapped; no link, no
 * ramp (the pipeline's own step, for tests and benches). 0, or SAFE on the base plane. */
static int tick_step(Tick *tk, double t, const double x[3]) {
    double at[3];
    if (tk->identity) {
        memcpy(at, x, sizeof at);
    } else {
        double d[3] = {x[0] - tk->origin[0], x[1] - tk->origin[1], x[2] - tk->origin[2]};
        to_device(tk, d, at);
    }
    double desired[3];
    Hit deep;
    int which = pipeline_contact(tk, t, x, desired, &deep);
    return render(tk, t, x, at, desired, 1.0, which, &deep) ? DONE : SAFE;
}

/* ------------------------------------------------------------- Tick for Python */

static void free_objs(Tick *self) {
    for (int i = 0; i < self->n_objs; i++) {
        Obj *o = &self->objs[i];
        Py_XDECREF(o->kernel);
        PyMem_Free(o->corner);
        PyMem_Free(o->creased);
        PyMem_Free(o->bone);
        PyMem_Free(o->reg);
    }
    PyMem_Free(self->objs);
    self->objs = NULL;
    self->n_objs = 0;
}

static void Tick_dealloc(Tick *self) {
    free_objs(self);
    if (self->row) PyBuffer_Release(&self->row_view);
    Py_XDECREF(self->link);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* a copy of a C-contiguous buffer of n items of `itemsize` bytes */
static void *copy_buffer(PyObject *obj, Py_ssize_t itemsize, Py_ssize_t n, const char *name) {
    Py_buffer view;
    if (PyObject_GetBuffer(obj, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    void *out = NULL;
    if (view.itemsize != itemsize || view.len != itemsize * n)
        PyErr_Format(PyExc_ValueError, "%s has %zd bytes, not %zd", name, view.len,
                     itemsize * n);
    else if ((out = PyMem_Malloc((size_t)view.len ? (size_t)view.len : 1)))
        memcpy(out, view.buf, (size_t)view.len);
    else
        PyErr_NoMemory();
    PyBuffer_Release(&view);
    return out;
}

static int parse_wall(PyObject *w, Wall *out) {
    PyObject *coeffs;
    if (!PyArg_ParseTuple(w, "(ddd)dOdd", &out->n[0], &out->n[1], &out->n[2], &out->offset,
                          &coeffs, &out->max_force, &out->damping))
        return -1;
    PyObject *seq = PySequence_Fast(coeffs, "ramp coefficients must be a sequence");
    if (!seq) return -1;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    if (n < 1 || n > 8) {
        Py_DECREF(seq);
        PyErr_Format(PyExc_ValueError, "a ramp of %zd coefficients (1 to 8)", n);
        return -1;
    }
    out->nc = (int)n;
    for (Py_ssize_t i = 0; i < n; i++) out->c[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
    Py_DECREF(seq);
    return PyErr_Occurred() ? -1 : 0;
}

/* ("mesh", kernel, (k, b, mu_s, mu_d, max_force), shading, corner_normals (F,3,3) f8,
 *  creased (F,3) u1, tissue (ks, nl, kb, margin, skin_layer) or None, bone_depth (V,) f8 or None)
 * ("plane", wall) ("corner", wall, wall); wall = ((nx, ny, nz), offset, coeffs, max_force, damping) */
static int parse_obj(PyObject *spec, Obj *o) {
    memset(o, 0, sizeof *o);
    o->proxy[0] = o->proxy[1] = o->proxy[2] = NAN;
    if (!PyTuple_Check(spec) || PyTuple_GET_SIZE(spec) < 2)
        return PyErr_SetString(PyExc_ValueError, "an object is a (kind, ...) tuple"), -1;
    const char *kind = PyUnicode_AsUTF8(PyTuple_GET_ITEM(spec, 0));
    if (!kind) return -1;
    if (!strcmp(kind, "plane")) {
        o->kind = K_PLANE;
        return parse_wall(PyTuple_GET_ITEM(spec, 1), &o->wall[0]);
    }
    if (!strcmp(kind, "corner")) {
        o->kind = K_CORNER;
        if (PyTuple_GET_SIZE(spec) != 3)
            return PyErr_SetString(PyExc_ValueError, "a corner has two walls"), -1;
        return parse_wall(PyTuple_GET_ITEM(spec, 1), &o->wall[0]) ||
                       parse_wall(PyTuple_GET_ITEM(spec, 2), &o->wall[1])
                   ? -1
                   : 0;
    }
    if (strcmp(kind, "mesh"))
        return PyErr_Format(PyExc_ValueError, "unknown object kind %s", kind), -1;
    o->kind = K_MESH;
    PyObject *kernel, *corner, *creased, *tissue, *bone;
    if (!PyArg_ParseTuple(spec, "sO(ddddd)pOOOO", &kind, &kernel, &o->k, &o->b, &o->mu_s,
                          &o->mu_d, &o->max_force, &o->shading, &corner, &creased, &tissue, &bone))
        return -1;
    if (!PyObject_TypeCheck(kernel, proxy_api->kernel_type))
        return PyErr_SetString(PyExc_TypeError, "a mesh needs its MeshIndex's kernel"), -1;
    Py_INCREF(kernel);
    o->kernel = kernel;
    proxy_api->arrays(kernel, &o->fd, &o->fv, &o->nf);
    if (o->shading) {
        if (!(o->corner = copy_buffer(corner, 8, 9 * o->nf, "corner normals"))) return -1;
        if (!(o->creased = copy_buffer(creased, 1, 3 * o->nf, "creases"))) return -1;
    }
    if (tissue != Py_None) {
        o->tissue = 1;
        if (!PyArg_ParseTuple(tissue, "ddddd", &o->ks, &o->nl, &o->kb, &o->margin,
                              &o->skin_layer))
            return -1;
        Py_buffer view;
        if (PyObject_GetBuffer(bone, &view, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
        o->nv = view.len / 8;
        PyBuffer_Release(&view);
        if (!(o->bone = copy_buffer(bone, 8, o->nv, "bone depth"))) return -1;
    }
    return 0;
}

/* Tick(link, row, constants, patterns, objects) */
static int Tick_init(Tick *self, PyObject *args, PyObject *Py_UNUSED(kwds)) {
    PyObject *link, *row, *patterns, *objects;
    Consts *c = &self->c;
    if (!PyArg_ParseTuple(args, "OO(ddddddddddd)OO", &link, &row, &c->singular,
                          &c->position_limit, &c->fk_rounding, &c->force_limit, &c->well_det,
                          &c->eps, &c->on_edge, &c->lift, &c->relax, &c->contains, &c->on_face,
                          &patterns, &objects))
        return -1;
    if (self->row) return PyErr_SetString(PyExc_RuntimeError, "tick already set up"), -1;
    if (link != Py_None && !PyObject_TypeCheck(link, &LinkType))
        return PyErr_SetString(PyExc_TypeError, "link must be a Link or None"), -1;
    if (PyObject_GetBuffer(row, &self->row_view, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0)
        return -1;
    if (self->row_view.len != ROW_SIZE * 8) {
        PyBuffer_Release(&self->row_view);
        return PyErr_Format(PyExc_ValueError, "the row must hold %d float64", ROW_SIZE), -1;
    }
    self->row = self->row_view.buf;
    if (link != Py_None) {
        Py_INCREF(link);
        self->link = (Link *)link;
    }
    PyObject *seq = PySequence_Fast(patterns, "patterns must be a sequence");
    if (!seq) return -1;
    if (PySequence_Fast_GET_SIZE(seq) != 26) {
        Py_DECREF(seq);
        return PyErr_SetString(PyExc_ValueError, "the nearest strategy has 26 patterns"), -1;
    }
    for (int p = 0; p < 26; p++)
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(seq, p), "iii", &self->patterns[p][0],
                              &self->patterns[p][1], &self->patterns[p][2])) {
            Py_DECREF(seq);
            return -1;
        }
    Py_DECREF(seq);
    seq = PySequence_Fast(objects, "objects must be a sequence");
    if (!seq) return -1;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    self->objs = PyMem_Calloc(n ? (size_t)n : 1, sizeof(Obj));
    if (!self->objs) return Py_DECREF(seq), PyErr_NoMemory(), -1;
    for (Py_ssize_t i = 0; i < n; i++) {
        self->n_objs = (int)i + 1;
        if (parse_obj(PySequence_Fast_GET_ITEM(seq, i), &self->objs[i]) < 0) {
            Py_DECREF(seq);
            return -1;
        }
    }
    Py_DECREF(seq);
    return 0;
}

/* configure(lx, lz, home (3), m_per_count, directions (3), t_min, t_max, strategy,
 *           yaw (cos, sin), origin (3), identity, period, ramp_s, ramp_below, resume_s,
 *           realtime, stale_s, lost_after_s) */
static PyObject *Tick_configure(Tick *self, PyObject *args) {
    if (!PyArg_ParseTuple(args, "dd(ddd)d(iii)ddi(dd)(ddd)pddddpdd", &self->lx, &self->lz,
                          &self->home[0], &self->home[1], &self->home[2], &self->per_count,
                          &self->dirs[0], &self->dirs[1], &self->dirs[2], &self->t_min,
                          &self->t_max, &self->strategy, &self->yc, &self->ys, &self->origin[0],
                          &self->origin[1], &self->origin[2], &self->identity, &self->period,
                          &self->ramp_s, &self->ramp_below, &self->resume_s, &self->realtime,
                          &self->stale_s, &self->lost_after_s))
        return NULL;
    if (self->strategy < 0 || self->strategy > 2)
        return PyErr_Format(PyExc_ValueError, "strategy %d is not 0, 1 or 2", self->strategy);
    Py_RETURN_NONE;
}

/* set_regions(i, regions): object i's regions, each (cx, cy, cz, radius, factor,
 * spring_factor, maxwell, shift, nx, ny, nz), in the renderer's order. */
static PyObject *Tick_set_regions(Tick *self, PyObject *args) {
    int i;
    PyObject *regions;
    if (!PyArg_ParseTuple(args, "iO", &i, &regions)) return NULL;
    if (i < 0 || i >= self->n_objs || self->objs[i].kind != K_MESH)
        return PyErr_Format(PyExc_IndexError, "object %d is not a mesh", i);
    PyObject *seq = PySequence_Fast(regions, "regions must be a sequence");
    if (!seq) return NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(seq);
    Reg *reg = PyMem_Calloc(n ? (size_t)n : 1, sizeof(Reg));
    if (!reg) return Py_DECREF(seq), PyErr_NoMemory();
    int shifted = 0, viscous = 0;
    for (Py_ssize_t k = 0; k < n; k++) {
        Reg *r = &reg[k];
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(seq, k), "ddddddddddd", &r->centre[0],
                              &r->centre[1], &r->centre[2], &r->radius, &r->factor, &r->spring,
                              &r->maxwell, &r->shift, &r->normal[0], &r->normal[1],
                              &r->normal[2])) {
            PyMem_Free(reg);
            Py_DECREF(seq);
            return NULL;
        }
        shifted += r->shift != 0.0;
        viscous += r->maxwell > 0.0;
    }
    Py_DECREF(seq);
    Obj *o = &self->objs[i];
    PyMem_Free(o->reg);
    o->reg = reg;
    o->n_reg = (int)n;
    o->n_shifted = shifted;
    o->n_viscous = viscous;
    Py_RETURN_NONE;
}

/* get_state() -> (gain, armed, resume_to, prev (t, x) or None, last_x or None,
 *                 [(proxy, faces, stuck, arm_m, dt) per object]) */
static PyObject *Tick_get_state(Tick *self, PyObject *Py_UNUSED(ignored)) {
    PyObject *objs = PyList_New(self->n_objs);
    if (!objs) return NULL;
    for (int i = 0; i < self->n_objs; i++) {
        Obj *o = &self->objs[i];
        PyObject *faces = PyList_New(o->n_faces);
        if (!faces) return Py_DECREF(objs), NULL;
        for (int k = 0; k < o->n_faces; k++)
            PyList_SET_ITEM(faces, k, PyLong_FromLongLong(o->faces[k]));
        PyObject *item = Py_BuildValue("((ddd)NOdd)", o->proxy[0], o->proxy[1], o->proxy[2],
                                       faces, o->stuck ? Py_True : Py_False, o->arm, o->dt);
        if (!item) return Py_DECREF(objs), NULL;
        PyList_SET_ITEM(objs, i, item);
    }
    PyObject *prev = self->has_prev ? Py_BuildValue("(d(ddd))", self->prev_t, self->prev_x[0],
                                                    self->prev_x[1], self->prev_x[2])
                                    : Py_NewRef(Py_None);
    PyObject *last = self->has_last_x ? Py_BuildValue("(ddd)", self->last_x[0], self->last_x[1],
                                                      self->last_x[2])
                                      : Py_NewRef(Py_None);
    if (!prev || !last) return Py_XDECREF(prev), Py_XDECREF(last), Py_DECREF(objs), NULL;
    return Py_BuildValue("(dOdNNN)", self->gain, self->armed ? Py_True : Py_False,
                         self->resume_to, prev, last, objs);
}

static int read_point(PyObject *obj, double out[3]) {
    return PyArg_ParseTuple(obj, "ddd", &out[0], &out[1], &out[2]) ? 0 : -1;
}

/* set_state(state): get_state()'s tuple, from Python's objects */
static PyObject *Tick_set_state(Tick *self, PyObject *args) {
    double gain, resume_to;
    int armed;
    PyObject *prev, *last, *objs;
    if (!PyArg_ParseTuple(args, "(dpdOOO)", &gain, &armed, &resume_to, &prev, &last, &objs))
        return NULL;
    PyObject *seq = PySequence_Fast(objs, "objects' states must be a sequence");
    if (!seq) return NULL;
    if (PySequence_Fast_GET_SIZE(seq) != self->n_objs) {
        Py_DECREF(seq);
        return PyErr_Format(PyExc_ValueError, "%d objects' states expected", self->n_objs);
    }
    for (int i = 0; i < self->n_objs; i++) {
        Obj *o = &self->objs[i];
        PyObject *proxy, *faces;
        int stuck;
        double arm, dt;
        if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(seq, i), "OOpdd", &proxy, &faces, &stuck,
                              &arm, &dt) ||
            read_point(proxy, o->proxy) < 0) {
            Py_DECREF(seq);
            return NULL;
        }
        PyObject *fs = PySequence_Fast(faces, "faces must be a sequence");
        if (!fs) return Py_DECREF(seq), NULL;
        Py_ssize_t n = PySequence_Fast_GET_SIZE(fs);
        o->n_faces = (int)(n < 4 ? n : 4);
        for (int k = 0; k < o->n_faces; k++)
            o->faces[k] = PyLong_AsLongLong(PySequence_Fast_GET_ITEM(fs, k));
        Py_DECREF(fs);
        o->stuck = stuck;
        o->arm = arm;
        o->dt = dt;
    }
    Py_DECREF(seq);
    self->gain = gain;
    self->armed = armed;
    self->resume_to = resume_to;
    self->has_prev = prev != Py_None;
    if (self->has_prev && !PyArg_ParseTuple(prev, "d(ddd)", &self->prev_t, &self->prev_x[0],
                                            &self->prev_x[1], &self->prev_x[2]))
        return NULL;
    self->has_last_x = last != Py_None;
    if (self->has_last_x && read_point(last, self->last_x) < 0) return NULL;
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

static PyObject *Tick_run(Tick *self, PyObject *arg) {
    double t = PyFloat_AsDouble(arg);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    if (!self->link) return PyErr_Format(PyExc_RuntimeError, "a tick without a link cannot run");
    return PyLong_FromLong(tick_run(self, t));
}

static PyObject *Tick_step(Tick *self, PyObject *const *args, Py_ssize_t nargs) {
    double x[3];
    if (nargs != 2) return PyErr_Format(PyExc_TypeError, "step(t, x) takes 2 arguments");
    double t = PyFloat_AsDouble(args[0]);
    if ((t == -1.0 && PyErr_Occurred()) || read_point(args[1], x) < 0) return NULL;
    return PyLong_FromLong(tick_step(self, t, x));
}

static PyMethodDef Tick_methods[] = {
    {"step", (PyCFunction)(void (*)(void))Tick_step, METH_FASTCALL,
     "step(t, x) -> 0, or SAFE on the base plane: HapticPipeline.step into the row."},
    {"run", (PyCFunction)Tick_run, METH_O,
     "run(t) -> what is left to Python (PYTHON, HELD, SAFE bits; 0: the tick is done)."},
    {"configure", (PyCFunction)Tick_configure, METH_VARARGS,
     "configure(...): the device's geometry, hardware, limits, strategy, placement, timing."},
    {"set_regions", (PyCFunction)Tick_set_regions, METH_VARARGS,
     "set_regions(i, regions): mesh object i's regions."},
    {"get_state", (PyCFunction)Tick_get_state, METH_NOARGS,
     "get_state(): the ramp, the pipeline's last step and every proxy's state."},
    {"set_state", (PyCFunction)Tick_set_state, METH_VARARGS,
     "set_state(state): get_state()'s tuple, from the Python objects."},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject TickType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "tchi_web.devices._servo.Tick",
    .tp_doc = "One device's servo tick, compiled (see tchi_web.devices.compiled).",
    .tp_basicsize = sizeof(Tick),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Tick_init,
    .tp_dealloc = (destructor)Tick_dealloc,
    .tp_methods = Tick_methods,
};


/* ------------------------------------------------------------ clearance (placement.py) */

/* _segment_distance: the least distance between segments p0-p1 and q0-q1, m */
static double segment_distance(const double p0[3], const double p1[3], const double q0[3],
                               const double q1[3]) {
    double d1[3] = {p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]};
    double d2[3] = {q1[0] - q0[0], q1[1] - q0[1], q1[2] - q0[2]};
    double r[3] = {p0[0] - q0[0], p0[1] - q0[1], p0[2] - q0[2]};
    double a = dot3(d1, d1), e = dot3(d2, d2), b = dot3(d1, d2), c = dot3(d1, r), f = dot3(d2, r);
    const double tiny = 1e-18;
    double denom = a * e - b * b, ae = a * e > tiny ? a * e : tiny;
    double s = denom > tiny * ae ? (b * f - c * e) / denom : 0.0;
    s = clampd(s, 0.0, 1.0);
    double t = e > tiny ? (b * s + f) / e : 0.0;
    if (t < 0.0) {
        t = 0.0;
        s = a > tiny ? clampd(-c / a, 0.0, 1.0) : 0.0;
    } else if (t > 1.0) {
        t = 1.0;
        s = a > tiny ? clampd((b - c) / a, 0.0, 1.0) : 0.0;
    }
    double gx = r[0] + s * d1[0] - t * d2[0];
    double gy = r[1] + s * d1[1] - t * d2[1];
    double gz = r[2] + s * d1[2] - t * d2[2];
    return sqrt(gx * gx + gy * gy + gz * gz);
}

static int read_points(PyObject *obj, double out[][3], int n) {
    PyObject *seq = PySequence_Fast(obj, "points must be a sequence");
    if (!seq) return -1;
    int ok = PySequence_Fast_GET_SIZE(seq) == n;
    for (int i = 0; ok && i < n; i++) ok = read_point(PySequence_Fast_GET_ITEM(seq, i), out[i]) == 0;
    Py_DECREF(seq);
    if (!ok && !PyErr_Occurred()) PyErr_Format(PyExc_ValueError, "%d points expected", n);
    return ok ? 0 : -1;
}

/* clearances(bases, tips, radius) -> (each, worst, (i, part_i, j, part_j)): every pair of
 * several devices at one pose (placement.device_clearances with clearance_floats), each
 * device's least distance NaN where it has no other (m). bases: each device's three base
 * points; tips: each one's fingertip or None. */
static PyObject *servo_clearances(PyObject *Py_UNUSED(m), PyObject *const *args,
                                  Py_ssize_t nargs) {
    enum { MAX_DEVICES = 16 };
    if (nargs != 3) return PyErr_Format(PyExc_TypeError, "clearances() takes 3 arguments");
    PyObject *bs = PySequence_Fast(args[0], "bases must be a sequence");
    if (!bs) return NULL;
    PyObject *ts = PySequence_Fast(args[1], "tips must be a sequence");
    if (!ts) return Py_DECREF(bs), NULL;
    Py_ssize_t n = PySequence_Fast_GET_SIZE(bs);
    double radius = PyFloat_AsDouble(args[2]);
    double base[MAX_DEVICES][3][3], tip[MAX_DEVICES][3], each[MAX_DEVICES];
    int has[MAX_DEVICES];
    PyObject *out = NULL;
    if (radius == -1.0 && PyErr_Occurred()) goto done;
    if (n > MAX_DEVICES || PySequence_Fast_GET_SIZE(ts) != n) {
        PyErr_Format(PyExc_ValueError, "bases and tips of up to %d devices", MAX_DEVICES);
        goto done;
    }
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *tp = PySequence_Fast_GET_ITEM(ts, i);
        has[i] = tp != Py_None;
        each[i] = INFINITY;
        if (read_points(PySequence_Fast_GET_ITEM(bs, i), base[i], 3) ||
            (has[i] && read_point(tp, tip[i])))
            goto done;
    }
    double worst = INFINITY;
    int parts[4] = {0, 0, 0, 0};
    for (Py_ssize_t i = 0; i < n; i++)
        for (Py_ssize_t j = i + 1; j < n; j++) {
            if (!has[i] || !has[j]) continue;
            const double(*ba)[3] = base[i], (*bb)[3] = base[j];
            const double *ta = tip[i], *tb = tip[j];
            double best = INFINITY;
            int pa = 0, pb = 0;
            for (int a = 0; a < 3; a++) {
                for (int b = 0; b < 3; b++) {
                    double d = segment_distance(ba[a], ta, bb[b], tb);
                    if (d < best) best = d, pa = a + 1, pb = b + 1;
                }
                double d = segment_distance(ba[a], ta, tb, tb) - radius;
                if (d < best) best = d, pa = a + 1, pb = 0;
            }
            for (int b = 0; b < 3; b++) {
                double d = segment_distance(bb[b], tb, ta, ta) - radius;
                if (d < best) best = d, pa = 0, pb = b + 1;
            }
            each[i] = best < each[i] ? best : each[i];
            each[j] = best < each[j] ? best : each[j];
            if (best < worst) {
                worst = best;
                parts[0] = (int)i, parts[1] = pa, parts[2] = (int)j, parts[3] = pb;
            }
        }
    PyObject *list = PyList_New(n);
    if (!list) goto done;
    for (Py_ssize_t i = 0; i < n; i++)
        PyList_SET_ITEM(list, i, PyFloat_FromDouble(each[i] < INFINITY ? each[i] : NAN));
    out = Py_BuildValue("(Nd(iiii))", list, worst, parts[0], parts[1], parts[2], parts[3]);
done:
    Py_DECREF(bs);
    Py_DECREF(ts);
    return out;
}

/* crc32(data) -> int: the frames' CRC-32 (IEEE 802.3, as zlib.crc32) */
static PyObject *servo_crc32(PyObject *Py_UNUSED(m), PyObject *arg) {
    Py_buffer view;
    if (PyObject_GetBuffer(arg, &view, PyBUF_SIMPLE) < 0) return NULL;
    uint32_t c = crc32_ieee(view.buf, (size_t)view.len);
    PyBuffer_Release(&view);
    return PyLong_FromUnsignedLong(c);
}

static PyMethodDef servo_functions[] = {
    {"crc32", servo_crc32, METH_O, "crc32(data) -> the CRC-32 the frames carry."},
    {"clearances", (PyCFunction)(void (*)(void))servo_clearances, METH_FASTCALL,
     "clearances(bases, tips, radius) -> (each m or NaN, worst m, (i, part, j, part))."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef servo_module = {
    .m_base = PyModuleDef_HEAD_INIT,
    .m_name = "_servo",
    .m_doc = "The servo tick, compiled (see tchi_web.devices.compiled).",
    .m_size = -1,
    .m_methods = servo_functions,
};

PyMODINIT_FUNC PyInit__servo(void) {
    crc_init();
    PyObject *kernel_module = PyImport_ImportModule("tchi_web.haptics._proxy");
    if (!kernel_module) return NULL;
    Py_DECREF(kernel_module);
    proxy_api = PyCapsule_Import("tchi_web.haptics._proxy._C_API", 0);
    if (!proxy_api) return NULL;
    if (proxy_api->version != TCHI_PROXY_API_VERSION) {
        PyErr_SetString(PyExc_ImportError, "tchi_web.haptics._proxy has another C API version");
        return NULL;
    }
    if (PyType_Ready(&LinkType) < 0 || PyType_Ready(&TickType) < 0) return NULL;
    PyObject *m = PyModule_Create(&servo_module);
    if (!m) return NULL;
    if (PyModule_AddObjectRef(m, "Link", (PyObject *)&LinkType) < 0 ||
        PyModule_AddObjectRef(m, "Tick", (PyObject *)&TickType) < 0 ||
        PyModule_AddIntConstant(m, "PYTHON", PYTHON) < 0 ||
        PyModule_AddIntConstant(m, "HELD", HELD) < 0 ||
        PyModule_AddIntConstant(m, "SAFE", SAFE) < 0 ||
        PyModule_AddIntConstant(m, "ROW_SIZE", ROW_SIZE) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
