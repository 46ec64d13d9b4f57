/* TCHI protocol v1.1, the device side: see tchi_device.h and docs/protocol.md. C99. */
#include "tchi_device.h"

#include <math.h>
#include <string.h>

static void put16(uint8_t *p, uint16_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}
static void put32(uint8_t *p, uint32_t v) {
    for (int i = 0; i < 4; i++) p[i] = (uint8_t)(v >> (8 * i));
}
static void put64(uint8_t *p, uint64_t v) {
    for (int i = 0; i < 8; i++) p[i] = (uint8_t)(v >> (8 * i));
}
static void putf(uint8_t *p, float f) {
    uint32_t v;
    memcpy(&v, &f, 4);
    put32(p, v);
}
static uint16_t get16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static uint32_t get32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}
static float getf(const uint8_t *p) {
    uint32_t v = get32(p);
    float f;
    memcpy(&f, &v, 4);
    return f;
}

uint32_t tchi_crc32(const uint8_t *data, size_t len) {
    uint32_t crc = 0xFFFFFFFFu;
    for (size_t i = 0; i < len; i++) {
        crc ^= data[i];
        for (int k = 0; k < 8; k++) crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
    }
    return crc ^ 0xFFFFFFFFu;
}

/* A frame of this device's into out: header, payload, CRC; its length (0 if out is short). */
static size_t frame(tchi_device *dev, uint8_t type, uint64_t now_us, const uint8_t *payload,
                    uint16_t n, uint8_t *out, size_t out_size) {
    size_t size = TCHI_HEADER_SIZE + (size_t)n + TCHI_CRC_SIZE;
    if (out_size < size) return 0;
    dev->seq += 1;
    out[0] = 0x54; /* 'T' */
    out[1] = 0x43; /* 'C' */
    out[2] = TCHI_VERSION;
    out[3] = type;
    put32(out + 4, dev->seq);
    put64(out + 8, now_us);
    put16(out + 16, n);
    if (n) memcpy(out + TCHI_HEADER_SIZE, payload, n);
    put32(out + TCHI_HEADER_SIZE + n, tchi_crc32(out, TCHI_HEADER_SIZE + (size_t)n));
    return size;
}

static void all_to(tchi_device *dev, float t) {
    for (int i = 0; i < 3; i++) dev->tensions[i] = t;
}

void tchi_init(tchi_device *dev, const tchi_config *cfg, uint64_t now_us) {
    memset(dev, 0, sizeof *dev);
    dev->cfg = *cfg;
    dev->last_command_us = now_us;
    all_to(dev, cfg->t_min);
}

static size_t device_info(tchi_device *dev, uint64_t now_us, uint8_t *out, size_t out_size) {
    const tchi_config *c = &dev->cfg;
    uint8_t p[TCHI_DEVICE_INFO_PAYLOAD];
    memset(p, 0, sizeof p);
    p[0] = TCHI_MINOR_VERSION;
    for (int i = 0; i < 3; i++) put16(p + 2 + 2 * i, c->version[i]);
    for (int i = 0; i < 3; i++) putf(p + 8 + 4 * i, c->home_lengths_m[i]);
    put32(p + 20, c->counts_per_turn);
    putf(p + 24, c->gear_ratio);
    for (int i = 0; i < 3; i++) p[28 + i] = (uint8_t)c->directions[i];
    putf(p + 32, c->pulley_radius_m);
    putf(p + 36, c->t_min);
    putf(p + 40, c->t_max);
    put32(p + 44, c->watchdog_us);
    put32(p + 48, c->sample_period_us);
    size_t name = strlen(c->firmware);
    memcpy(p + 52, c->firmware, name > 20 ? 20 : name);
    return frame(dev, TCHI_DEVICE_INFO, now_us, p, sizeof p, out, out_size);
}

/* Newer than the newest accepted COMMAND: 1 to 2^31 - 1 ahead, modulo 2^32. */
static int newer(uint32_t seq, uint32_t newest) {
    uint32_t delta = seq - newest;
    return delta != 0 && delta < 0x80000000u;
}

static void command(tchi_device *dev, uint32_t seq, const uint8_t *p, uint16_t n,
                    uint64_t now_us) {
    if (!dev->enabled) return;              /* ignored while disabled, and no fault */
    if (!newer(seq, dev->newest)) return;   /* stale or repeated: dropped */
    dev->newest = seq;
    if (n != TCHI_COMMAND_PAYLOAD) {
        dev->corrupt += 1;
        return;
    }
    uint8_t mode = p[0];
    float v[3] = {getf(p + 1), getf(p + 5), getf(p + 9)};
    if (mode > 1 || !isfinite(v[0]) || !isfinite(v[1]) || !isfinite(v[2])) {
        dev->faults |= TCHI_BAD_COMMAND; /* ignored; latched until ENABLE */
        return;
    }
    const tchi_config *c = &dev->cfg;
    int clamped = 0;
    for (int i = 0; i < 3; i++) {
        float t = v[i];
        if (mode == 1) t = v[i] * c->torque_constant * c->gear_ratio / c->pulley_radius_m;
        if (t < c->t_min) { /* float32 against float32: 0.22f is no clamp of 0.22f */
            t = c->t_min;
            clamped = 1;
        } else if (t > c->t_max) {
            t = c->t_max;
            clamped = 1;
        }
        dev->tensions[i] = t;
    }
    dev->saturated = clamped;
    dev->last_command_us = now_us;
}

/* A whole frame already checked: act on it; any answer goes to out. */
static size_t handle(tchi_device *dev, const uint8_t *f, uint64_t now_us, uint8_t *out,
                     size_t out_size) {
    uint8_t type = f[3];
    uint32_t seq = get32(f + 4);
    uint16_t n = get16(f + 16);
    dev->received += 1;
    switch (type) {
    case TCHI_ENABLE: /* a new session, whatever its number */
        dev->enabled = 1;
        dev->faults = 0;
        dev->saturated = 0;
        dev->last_command_us = now_us;
        dev->newest = seq; /* COMMANDs must be newer than this ENABLE */
        return device_info(dev, now_us, out, out_size);
    case TCHI_DISABLE: /* always obeyed: the safe direction */
        dev->enabled = 0;
        dev->saturated = 0;
        all_to(dev, dev->cfg.t_min);
        return 0;
    case TCHI_COMMAND:
        command(dev, seq, f + TCHI_HEADER_SIZE, n, now_us);
        return 0;
    default: /* HEARTBEAT keeps a link alive but does not feed the watchdog; others ignored */
        return 0;
    }
}

/* The length of the valid frame at data, 0 if it is not one (or not complete). */
static size_t check(const uint8_t *data, size_t len) {
    if (len < TCHI_HEADER_SIZE + TCHI_CRC_SIZE) return 0;
    if (data[0] != 0x54 || data[1] != 0x43 || data[2] != TCHI_VERSION) return 0;
    uint16_t n = get16(data + 16);
    if (n > TCHI_MAX_PAYLOAD) return 0;
    size_t size = TCHI_HEADER_SIZE + (size_t)n + TCHI_CRC_SIZE;
    if (len < size) return 0;
    if (get32(data + TCHI_HEADER_SIZE + n) != tchi_crc32(data, TCHI_HEADER_SIZE + (size_t)n))
        return 0;
    return size;
}

size_t tchi_receive(tchi_device *dev, const uint8_t *data, size_t len, uint64_t now_us,
                    uint8_t *out, size_t out_size) {
    size_t size = check(data, len);
    if (size == 0 || size != len) { /* a datagram is exactly one frame */
        dev->corrupt += 1;
        return 0;
    }
    return handle(dev, data, now_us, out, out_size);
}

size_t tchi_feed(tchi_device *dev, const uint8_t *data, size_t len, uint64_t now_us,
                 uint8_t *out, size_t out_size) {
    size_t written = 0;
    while (len > 0) {
        size_t room = sizeof dev->stream - dev->stream_fill;
        size_t take = len < room ? len : room;
        memcpy(dev->stream + dev->stream_fill, data, take);
        dev->stream_fill += take;
        data += take;
        len -= take;
        for (;;) {
            uint8_t *b = dev->stream;
            size_t fill = dev->stream_fill, start = 0;
            while (start + 1 < fill && !(b[start] == 0x54 && b[start + 1] == 0x43)) start++;
            if (start > 0) { /* garbage before a magic: dropped */
                dev->corrupt += 1;
                memmove(b, b + start, fill - start);
                dev->stream_fill = fill -= start;
            }
            if (fill < TCHI_HEADER_SIZE) break;
            if (!(b[0] == 0x54 && b[1] == 0x43)) break; /* one byte that may start a magic */
            uint16_t n = get16(b + 16);
            size_t size = TCHI_HEADER_SIZE + (size_t)n + TCHI_CRC_SIZE;
            if (n <= TCHI_MAX_PAYLOAD && fill < size) break; /* wait for the rest */
            size_t ok = check(b, fill);
            if (ok == 0) { /* not a frame here: drop one byte and look for the next magic */
                dev->corrupt += 1;
                memmove(b, b + 1, fill - 1);
                dev->stream_fill = fill - 1;
                continue;
            }
            written += handle(dev, b, now_us, out + written, out_size - written);
            memmove(b, b + ok, fill - ok);
            dev->stream_fill = fill - ok;
        }
    }
    return written;
}

size_t tchi_tick(tchi_device *dev, uint64_t now_us, const int32_t counts[3], uint8_t *out,
                 size_t out_size) {
    uint64_t age = now_us - dev->last_command_us;
    if (dev->enabled && age > dev->cfg.watchdog_us) {
        dev->enabled = 0;
        dev->saturated = 0;
        dev->faults |= TCHI_WATCHDOG;
        all_to(dev, dev->cfg.t_min);
    }
    uint8_t p[TCHI_SAMPLE_PAYLOAD];
    for (int i = 0; i < 3; i++) put32(p + 4 * i, (uint32_t)counts[i]);
    for (int i = 0; i < 3; i++) putf(p + 12 + 4 * i, dev->tensions[i]);
    put32(p + 24, age > 0xFFFFFFFFu ? 0xFFFFFFFFu : (uint32_t)age);
    uint16_t status = TCHI_CALIBRATED;
    if (dev->enabled) status |= TCHI_ENABLED;
    if (dev->saturated) status |= TCHI_SATURATED;
    put16(p + 28, status);
    put16(p + 30, dev->faults);
    return frame(dev, TCHI_SAMPLE, now_us, p, sizeof p, out, out_size);
}
