/* Example C client of `cablepose serve`: send a CSV log at its own rate over UDP, record the replies.
 *
 *   cc -O2 -std=c11 -Iinclude examples/serve_client.c -o serve_client -lm
 *   ./serve_client [--realtime [PRIO] | --no-realtime] LOG.csv REPLIES.csv [PORT] [N_CABLES]
 *
 * LOG.csv: a header line naming the columns t, l1..ln, sigma1..sigman, roll, pitch, yaw (SI; other
 * columns are ignored; an empty cell is a missing reading). Each row is sent when its t is due
 * (relative to the first row) and the client waits for the reply until the next row is due; a
 * reply not back by then is lost. REPLIES.csv: seq, t, status, flags, round trip (s), solve time (s),
 * horizon (s), pose and the std of the tangent v (m, platform frame). Loopback only: the server is at 127.0.0.1.
 *
 * Scheduling, as a 1 kHz controller on Linux runs (the options of `cablepose serve` and of the Python
 * example): by default SCHED_FIFO 80 where the system permits it (root, CAP_SYS_NICE or an rtprio
 * limit), else a one-line notice on stderr and the normal scheduler; --realtime [PRIO] asks for
 * SCHED_FIFO at PRIO with the memory locked (mlockall) and warns for what is refused; --no-realtime
 * stays under the normal scheduler. Under SCHED_FIFO, 0.2 s of CPU without sleeping puts the client
 * back under the normal scheduler (RLIMIT_RTTIME, where the system has it). The last line says which.
 */
#define _POSIX_C_SOURCE 200809L
#define _DEFAULT_SOURCE /* RLIMIT_RTTIME, SIGXCPU */
#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <netinet/in.h>
#include <poll.h>
#include <sched.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include "cablepose_serve.h"

#define MAX_LINE 65536
#define MAX_COLS 256
#define DEFAULT_PRIORITY 80 /* serve's default; --realtime without a value */
#define WATCHDOG_US 200000  /* real-time CPU without sleeping before the client demotes itself */

#if defined(RLIMIT_RTTIME) && defined(SIGXCPU)
static void demote(int sig) {
    (void)sig;
    struct sched_param p = {0};
    sched_setscheduler(0, SCHED_OTHER, &p);
    static const char msg[] = "serve_client: warning: ran 0.2 s of CPU under SCHED_FIFO without sleeping: back to "
                              "the normal scheduler\n";
    ssize_t w = write(2, msg, sizeof msg - 1);
    (void)w;
}
#endif

/* The scheduling (mode 0: default, 1: --realtime PRIO, -1: --no-realtime); its description in desc. */
static void scheduling(int mode, int prio, char *desc, size_t n) {
    if (mode < 0) { snprintf(desc, n, "normal scheduler (--no-realtime)"); return; }
    int policy = sched_getscheduler(0);
    if (mode == 0 && (policy == SCHED_FIFO || policy == SCHED_RR)) { /* chrt: the caller's choice */
        struct sched_param cur;
        sched_getparam(0, &cur);
        snprintf(desc, n, "%s %d (set by the caller, kept)", policy == SCHED_FIFO ? "SCHED_FIFO" : "SCHED_RR",
                 cur.sched_priority);
        return;
    }
    struct sched_param p = {0};
    p.sched_priority = prio;
    if (sched_setscheduler(0, SCHED_FIFO, &p) != 0) {
        const char *why = errno == EPERM ? "SCHED_FIFO is not permitted (needs root, CAP_SYS_NICE or an rtprio limit)"
                                         : strerror(errno);
        fprintf(stderr, "serve_client: %s: %s; running under the normal scheduler%s\n", mode ? "warning" : "notice",
                why, mode ? "" : " (--no-realtime to skip the attempt)");
        snprintf(desc, n, "normal scheduler");
        return;
    }
    int locked = 0;
    if (mode == 1) {
        locked = mlockall(MCL_CURRENT | MCL_FUTURE) == 0;
        if (!locked)
            fprintf(stderr, "serve_client: warning: --realtime: mlockall refused: %s; memory not locked\n",
                    strerror(errno));
    }
    int dog = 0;
#if defined(RLIMIT_RTTIME) && defined(SIGXCPU)
    struct rlimit lim;
    if (getrlimit(RLIMIT_RTTIME, &lim) == 0) {
        lim.rlim_cur = lim.rlim_max != RLIM_INFINITY && lim.rlim_max < WATCHDOG_US ? lim.rlim_max : WATCHDOG_US;
        struct sigaction sa;
        memset(&sa, 0, sizeof sa);
        sa.sa_handler = demote;
        dog = sigaction(SIGXCPU, &sa, NULL) == 0 && setrlimit(RLIMIT_RTTIME, &lim) == 0;
    }
#endif
    snprintf(desc, n, "SCHED_FIFO %d%s%s%s", prio, mode ? "" : " (default where permitted)",
             locked ? ", memory locked" : "", dog ? ", watchdog 0.2 s" : "");
}

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

/* split a CSV line in place (no quoting); empty fields kept */
static int split(char *line, char **cols, int max) {
    int n = 0;
    char *p = line;
    cols[n++] = p;
    for (; *p && n < max; p++) {
        if (*p == ',') { *p = '\0'; cols[n++] = p + 1; }
        else if (*p == '\n' || *p == '\r') { *p = '\0'; break; }
    }
    return n;
}

int main(int argc, char **argv) {
    int rt_mode = 0, rt_prio = DEFAULT_PRIORITY;
    const char *prog = argv[0];
    while (argc > 1 && strncmp(argv[1], "--", 2) == 0) { /* the options, before the positional arguments */
        if (strcmp(argv[1], "--no-realtime") == 0) rt_mode = -1;
        else if (strcmp(argv[1], "--realtime") == 0) {
            rt_mode = 1;
            char *end;
            long v = argc > 2 ? strtol(argv[2], &end, 10) : 0;
            if (argc > 2 && *end == '\0' && argv[2][0] != '\0') {
                if (v < 1 || v > 99) { fprintf(stderr, "--realtime %s: expected a priority 1-99\n", argv[2]); return 2; }
                rt_prio = (int)v;
                argv++, argc--;
            }
        } else { fprintf(stderr, "unknown option %s\n", argv[1]); return 2; }
        argv++, argc--;
    }
    if (argc < 3) {
        fprintf(stderr, "usage: %s [--realtime [PRIO] | --no-realtime] LOG.csv REPLIES.csv [PORT] [N_CABLES]\n", prog);
        return 2;
    }
    int port = argc > 3 ? atoi(argv[3]) : CPS_DEFAULT_PORT;
    int n = argc > 4 ? atoi(argv[4]) : 4;
    int m = 2 * n + 3;
    if (!cps_little_endian() || m > CPS_MAX_CHANNELS || n < 1) {
        fprintf(stderr, "unsupported host or channel count\n");
        return 2;
    }
    FILE *in = fopen(argv[1], "r");
    FILE *out = fopen(argv[2], "w");
    if (!in || !out) { perror("open"); return 2; }
    static char line[MAX_LINE];
    char *cols[MAX_COLS];
    if (!fgets(line, sizeof line, in)) { fprintf(stderr, "empty log\n"); return 2; }
    int nc = split(line, cols, MAX_COLS);
    int idx_t = -1, idx[CPS_MAX_CHANNELS];
    char name[32];
    for (int j = 0; j < m; j++) idx[j] = -1;
    for (int c = 0; c < nc; c++) {
        if (strcmp(cols[c], "t") == 0) idx_t = c;
        for (int j = 0; j < m; j++) {
            if (j < n) snprintf(name, sizeof name, "l%d", j + 1);
            else if (j < 2 * n) snprintf(name, sizeof name, "sigma%d", j - n + 1);
            else snprintf(name, sizeof name, "%s", (const char *[]){"roll", "pitch", "yaw"}[j - 2 * n]);
            if (strcmp(cols[c], name) == 0) idx[j] = c;
        }
    }
    if (idx_t < 0) { fprintf(stderr, "no column t\n"); return 2; }

    int sock = socket(AF_INET, SOCK_DGRAM, 0);
    struct sockaddr_in addr;
    memset(&addr, 0, sizeof addr);
    addr.sin_family = AF_INET;
    addr.sin_port = htons((uint16_t)port);
    addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    if (sock < 0 || connect(sock, (struct sockaddr *)&addr, sizeof addr) != 0) { perror("socket"); return 2; }

    fprintf(out, "seq,t,status,flags,rtt_s,solve_s,horizon_s,x,y,z,roll,pitch,yaw,std_vx,std_vy,std_vz\n");
    char sched_desc[160];
    scheduling(rt_mode, rt_prio, sched_desc, sizeof sched_desc); /* after the set-up, for the replay */
    unsigned char pkt[CPS_REQUEST_SIZE(CPS_MAX_CHANNELS)], rbuf[512];
    double values[CPS_MAX_CHANNELS], t0 = NAN, start = now_s() + 0.01;
    uint64_t seq = 0;
    long sent = 0, lost = 0;
    /* one row ahead, so the reply wait knows when the next row is due */
    int have = fgets(line, sizeof line, in) != NULL;
    while (have) {
        nc = split(line, cols, MAX_COLS);
        double t = idx_t < nc ? strtod(cols[idx_t], NULL) : NAN;
        for (int j = 0; j < m; j++)
            values[j] = (idx[j] >= 0 && idx[j] < nc && cols[idx[j]][0]) ? strtod(cols[idx[j]], NULL) : NAN;
        if (isnan(t0)) t0 = t;
        double due = start + (t - t0);
        while (now_s() < due) { struct timespec s = {0, 100000}; nanosleep(&s, NULL); }
        size_t len = cps_encode_request(pkt, ++seq, t, NAN, values, m, 0);
        double sent_at = now_s();
        if (send(sock, pkt, len, 0) < 0) { perror("send"); return 1; }
        sent++;
        have = fgets(line, sizeof line, in) != NULL;
        double next_due = have ? start + (strtod(line, NULL) - t0) : sent_at + 0.05;
        /* (the t column is assumed first when computing next_due; otherwise the wait is 50 ms) */
        if (idx_t != 0) next_due = sent_at + 0.05;
        int answered = 0;
        while (!answered) {
            int wait_ms = (int)ceil(1e3 * (next_due - now_s()));
            struct pollfd pfd = {sock, POLLIN, 0};
            if (poll(&pfd, 1, wait_ms > 0 ? wait_ms : 0) <= 0) break;
            ssize_t got = recv(sock, rbuf, sizeof rbuf, 0);
            cps_reply r;
            if (got < 0 || cps_decode_reply(rbuf, (size_t)got, &r) != 0) continue;
            if (r.seq != seq) continue; /* an older reply that came late: ignore */
            answered = 1;
            fprintf(out, "%llu,%.9f,%u,%u,%.9f,%.9f,%.9f,%.9g,%.9g,%.9g,%.9g,%.9g,%.9g,%.6g,%.6g,%.6g\n",
                    (unsigned long long)r.seq, t, r.status, r.flags, now_s() - sent_at, r.solve_time, r.horizon,
                    r.pose[0], r.pose[1], r.pose[2], r.pose[3], r.pose[4], r.pose[5],
                    sqrt(cps_cov(&r, 3, 3)), sqrt(cps_cov(&r, 4, 4)), sqrt(cps_cov(&r, 5, 5)));
        }
        if (!answered) lost++;
    }
    struct sched_param normal = {0};
    sched_setscheduler(0, SCHED_OTHER, &normal); /* the replay is over */
    fclose(in);
    fclose(out);
    close(sock);
    printf("%ld packets sent, %ld replies lost (%s)\n", sent, lost, sched_desc);
    return 0;
}
