/* A POSIX harness for the portable core: the device over UDP on Linux, with a simulated
 * finger and cables in place of the encoders and motors, at a fixed rate.
 *
 *   cc -O2 -o tchi-fw firmware/tchi_device.c firmware/posix_udp.c -lm
 *   ./tchi-fw --listen 127.0.0.1:9520 --lx 1.2 --lz 1.2 --start -0.4,0.3,-0.4
 *
 * It prints "listening on udp://HOST:PORT" (port 0 picks one), answers whoever sent it the
 * last valid frame, and stops on SIGTERM or SIGINT with the cables at t_min. The simulated
 * user holds the finger at --start with a spring (300 N/m, 8 N·s/m, 0.15 kg), as
 * `tchi-web emulate --script hold` does, so the same host tests run against both.
 *
 * A port to a microcontroller replaces this file: see firmware/README.md. */
#define _POSIX_C_SOURCE 200809L
#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <netinet/in.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "tchi_device.h"

static volatile sig_atomic_t stopping = 0;
static void on_signal(int sig) {
    (void)sig;
    stopping = 1;
}

static uint64_t now_us(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000u + (uint64_t)ts.tv_nsec / 1000u;
}

/* The world the port would measure: a finger on a spring, pulled by three cables. */
typedef struct {
    double lx, lz;
    double x[3], v[3], goal[3];
    double mass, k, b, friction;
} world;

static void unit_vectors(const world *w, const double x[3], double u[9], double L[3]) {
    double base[3][3] = {{-w->lx, 0, 0}, {0, 0, 0}, {0, 0, -w->lz}};
    for (int i = 0; i < 3; i++) {
        double d[3] = {base[i][0] - x[0], base[i][1] - x[1], base[i][2] - x[2]};
        L[i] = sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
        for (int j = 0; j < 3; j++) u[3 * i + j] = d[j] / L[i];
    }
}

static void step(world *w, const float tension[3], double dt) {
    int n = (int)ceil(dt / 5e-4 - 1e-9);
    if (n < 1) n = 1;
    double h = dt / n;
    for (int s = 0; s < n; s++) {
        double u[9], L[3], p[3] = {w->x[0], w->x[1] > 1e-3 ? w->x[1] : 1e-3, w->x[2]};
        unit_vectors(w, p, u, L);
        double felt[3];
        for (int i = 0; i < 3; i++) { /* dL_i/dt = -u_i·v; transmission friction resists it */
            double rate = -(u[3 * i] * w->v[0] + u[3 * i + 1] * w->v[1] + u[3 * i + 2] * w->v[2]);
            felt[i] = tension[i] + w->friction * tanh(rate / 0.005);
            if (felt[i] < 0) felt[i] = 0;
        }
        for (int j = 0; j < 3; j++) {
            double cable = u[j] * felt[0] + u[3 + j] * felt[1] + u[6 + j] * felt[2];
            w->v[j] += h * (cable + w->k * (w->goal[j] - w->x[j]) - w->b * w->v[j]) / w->mass;
            w->x[j] += h * w->v[j];
        }
        if (w->x[1] < 0.01) { /* the finger cannot pass the base plane */
            w->x[1] = 0.01;
            if (w->v[1] < 0) w->v[1] = 0;
        }
    }
}

static int parse3(const char *text, double out[3]) {
    return sscanf(text, "%lf,%lf,%lf", &out[0], &out[1], &out[2]) == 3;
}

static int usage(const char *why) {
    fprintf(stderr, "tchi-fw: %s\n", why);
    return 2;
}

int main(int argc, char **argv) {
    tchi_config cfg = {
        .home_lengths_m = {0.4f, 0.6f, 1.0f},
        .counts_per_turn = 2000,
        .gear_ratio = 5.9f,
        .directions = {1, 1, 1},
        .pulley_radius_m = 0.010f,
        .t_min = 0.22f,
        .t_max = 16.638f,
        .torque_constant = 0.0385f,
        .watchdog_us = 20000,
        .sample_period_us = 1000,
        .firmware = "tchi-fw posix-udp",
        .version = {1, 1, 0},
    };
    world w = {.lx = 0.8, .lz = 0.9, .x = {-0.4, 0.3, -0.4}, .mass = 0.15, .k = 300.0,
               .b = 8.0, .friction = 0.03};
    char host[64] = "127.0.0.1";
    int port = 9520;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        double h[3];
        if (!v) return usage("every option takes a value");
        if (!strcmp(a, "--listen")) {
            const char *colon = strrchr(v, ':');
            if (!colon || colon - v >= (long)sizeof host) return usage("--listen HOST:PORT");
            memcpy(host, v, (size_t)(colon - v));
            host[colon - v] = 0;
            port = atoi(colon + 1);
        } else if (!strcmp(a, "--lx")) w.lx = atof(v);
        else if (!strcmp(a, "--lz")) w.lz = atof(v);
        else if (!strcmp(a, "--start")) { if (!parse3(v, w.x)) return usage("--start X,Y,Z"); }
        else if (!strcmp(a, "--home")) {
            if (!parse3(v, h)) return usage("--home L1,L2,L3");
            for (int k = 0; k < 3; k++) cfg.home_lengths_m[k] = (float)h[k];
        } else if (!strcmp(a, "--counts-per-turn")) cfg.counts_per_turn = (uint32_t)atol(v);
        else if (!strcmp(a, "--gear")) cfg.gear_ratio = (float)atof(v);
        else if (!strcmp(a, "--radius")) cfg.pulley_radius_m = (float)atof(v);
        else if (!strcmp(a, "--t-min")) cfg.t_min = (float)atof(v);
        else if (!strcmp(a, "--t-max")) cfg.t_max = (float)atof(v);
        else if (!strcmp(a, "--watchdog-ms")) cfg.watchdog_us = (uint32_t)(atof(v) * 1000.0);
        else if (!strcmp(a, "--rate")) cfg.sample_period_us = (uint32_t)(1e6 / atof(v));
        else return usage("unknown option (see the comment at the top of posix_udp.c)");
        i++;
    }
    if (!(cfg.t_min >= 0 && cfg.t_min < cfg.t_max) || cfg.sample_period_us == 0)
        return usage("need 0 <= t_min < t_max and a rate > 0");
    memcpy(w.goal, w.x, sizeof w.goal);

    int sock = socket(AF_INET, SOCK_DGRAM, 0);
    struct sockaddr_in addr = {.sin_family = AF_INET, .sin_port = htons((uint16_t)port)};
    if (sock < 0 || inet_pton(AF_INET, host, &addr.sin_addr) != 1 ||
        bind(sock, (struct sockaddr *)&addr, sizeof addr) != 0) {
        fprintf(stderr, "tchi-fw: cannot listen on %s:%d (%s)\n", host, port, strerror(errno));
        return 2;
    }
    socklen_t alen = sizeof addr;
    getsockname(sock, (struct sockaddr *)&addr, &alen);
    printf("listening on udp://%s:%d\n", host, ntohs(addr.sin_port));
    fflush(stdout);
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);

    tchi_device dev;
    uint64_t t = now_us();
    tchi_init(&dev, &cfg, t);
    struct sockaddr_in peer;
    int have_peer = 0;
    uint8_t in[2048], out[TCHI_MAX_FRAME];
    const double pi = 3.14159265358979323846;
    double mpc = 2.0 * pi * cfg.pulley_radius_m / ((double)cfg.counts_per_turn * cfg.gear_ratio);
    uint64_t next = t, last = t, sent = 0;
    while (!stopping) {
        for (;;) { /* every datagram waiting */
            struct sockaddr_in from;
            socklen_t flen = sizeof from;
            ssize_t n = recvfrom(sock, in, sizeof in, MSG_DONTWAIT, (struct sockaddr *)&from,
                                 &flen);
            if (n < 0) break;
            uint32_t before = dev.received;
            size_t answer = tchi_receive(&dev, in, (size_t)n, now_us(), out, sizeof out);
            if (dev.received != before) { /* a valid frame: answer whoever sent it */
                peer = from;
                have_peer = 1;
            }
            if (answer && have_peer)
                sendto(sock, out, answer, 0, (struct sockaddr *)&peer, sizeof peer);
        }
        uint64_t now = now_us();
        double dt = (double)(now - last) / 1e6;
        step(&w, dev.tensions, dt > 0.01 ? 0.01 : dt);
        last = now;
        double u[9], L[3];
        unit_vectors(&w, w.x, u, L);
        int32_t counts[3];
        for (int i = 0; i < 3; i++)
            counts[i] = (int32_t)lrint(cfg.directions[i] * (L[i] - cfg.home_lengths_m[i]) / mpc);
        size_t n = tchi_tick(&dev, now, counts, out, sizeof out);
        if (n && have_peer) {
            sendto(sock, out, n, 0, (struct sockaddr *)&peer, sizeof peer);
            sent++;
        }
        next += cfg.sample_period_us;
        now = now_us();
        if (next > now) {
            uint64_t wait = next - now;
            struct timespec ts = {(time_t)(wait / 1000000u), (long)(wait % 1000000u) * 1000};
            nanosleep(&ts, NULL);
        } else {
            next = now; /* late: do not try to catch up */
        }
    }
    printf("stopped: %llu samples sent, %u frames received, %u corrupt\n",
           (unsigned long long)sent, dev.received, dev.corrupt);
    close(sock);
    return 0;
}
