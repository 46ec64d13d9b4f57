/* TCHI protocol v1.1, the device side: a portable core (frame codec, CRC-32, session and
 * sequence window, watchdog, clamping, status and faults). No I/O, no allocation, no clock of
 * its own: the port calls it with the bytes it received, the time, and the encoder counts, and
 * sends what it writes out. docs/protocol.md is the contract; tchi-web conformance checks it.
 *
 * Units: m, N, µs. Everything on the wire is little-endian, whatever the CPU. */
#ifndef TCHI_DEVICE_H
#define TCHI_DEVICE_H

#include <stddef.h>
#include <stdint.h>

#define TCHI_VERSION 1 /* the header's version byte: the major version */
#define TCHI_MINOR_VERSION 1
#define TCHI_HEADER_SIZE 18
#define TCHI_CRC_SIZE 4
#define TCHI_MAX_PAYLOAD 256
#define TCHI_MAX_FRAME (TCHI_HEADER_SIZE + TCHI_MAX_PAYLOAD + TCHI_CRC_SIZE)
#define TCHI_SAMPLE_PAYLOAD 32
#define TCHI_COMMAND_PAYLOAD 13
#define TCHI_DEVICE_INFO_PAYLOAD 72

enum tchi_type {
    TCHI_SAMPLE = 1,
    TCHI_COMMAND = 2,
    TCHI_ENABLE = 3,
    TCHI_DISABLE = 4,
    TCHI_HEARTBEAT = 5,
    TCHI_DEVICE_INFO = 6,
};
enum tchi_status { TCHI_ENABLED = 1, TCHI_CALIBRATED = 2, TCHI_SATURATED = 4 };
enum tchi_fault {
    TCHI_WATCHDOG = 1,
    TCHI_ENCODER = 2,
    TCHI_OVERCURRENT = 4,
    TCHI_BAD_COMMAND = 8,
};

/* The hardware record, sent in DEVICE_INFO. */
typedef struct {
    float home_lengths_m[3];    /* cable lengths where the encoders read zero, m */
    uint32_t counts_per_turn;   /* encoder counts per motor turn (lines x quadrature) */
    float gear_ratio;           /* motor turns per pulley turn */
    int8_t directions[3];       /* +1: counts grow as the cable pays out; -1: they fall */
    float pulley_radius_m;      /* m */
    float t_min, t_max;         /* the device's own clamp, N */
    float torque_constant;      /* motor torque constant, N·m/A (for mode 1, currents) */
    uint32_t watchdog_us;       /* no valid COMMAND for this long: cables to t_min */
    uint32_t sample_period_us;  /* the port's tick */
    char firmware[21];          /* name, ASCII, up to 20 characters */
    uint16_t version[3];        /* firmware major, minor, patch */
} tchi_config;

typedef struct {
    tchi_config cfg;
    int enabled;               /* a session is running */
    int saturated;             /* the last applied COMMAND was clamped */
    uint16_t faults;           /* latched until ENABLE */
    uint64_t last_command_us;  /* the last valid COMMAND (or ENABLE, or power-up) */
    uint32_t seq;              /* this device's frame numbers */
    uint32_t newest;           /* the newest COMMAND number accepted in this session */
    float tensions[3];         /* what the motors are to apply, N */
    uint32_t received;         /* intact frames */
    uint32_t corrupt;          /* frames or bytes dropped as garbage */
    uint8_t stream[2 * TCHI_MAX_FRAME]; /* a serial port's bytes not yet framed */
    size_t stream_fill;
} tchi_device;

/* Power-up: disabled, cables at t_min, numbering from 1. */
void tchi_init(tchi_device *dev, const tchi_config *cfg, uint64_t now_us);

/* One received frame (a UDP datagram). Any answer (DEVICE_INFO to an ENABLE) is written to
 * out; returns its length, 0 for none. Garbage is counted and ignored. */
size_t tchi_receive(tchi_device *dev, const uint8_t *data, size_t len, uint64_t now_us,
                    uint8_t *out, size_t out_size);

/* Bytes from a serial line: every complete frame is handled as tchi_receive does, resyncing
 * on the magic after garbage; the answers are written to out one after another. */
size_t tchi_feed(tchi_device *dev, const uint8_t *data, size_t len, uint64_t now_us,
                 uint8_t *out, size_t out_size);

/* Once a period: the watchdog, then the SAMPLE frame for these encoder counts, into out
 * (returns its length). The port then applies dev->tensions (N) to the motors. */
size_t tchi_tick(tchi_device *dev, uint64_t now_us, const int32_t counts[3], uint8_t *out,
                 size_t out_size);

/* CRC-32 (IEEE 802.3, as zlib): reflected polynomial 0xEDB88320, init and final XOR ~0. */
uint32_t tchi_crc32(const uint8_t *data, size_t len);

#endif
