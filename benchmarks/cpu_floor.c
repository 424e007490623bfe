/* The bench's frame exchange at 1 kHz in C: the machine's own floor for benchmarks/cpu_floor.py.
 *
 * Four processes on loopback UDP, one datagram per frame and receiver: the plant ticks on absolute
 * deadlines, sends PLANT_STATE to the ECU, the controller and the listener, and waits for both
 * answers; the ECU answers ECU_STATUS, the controller GAP_CMD, each to the three others.
 *
 *   cpu_floor TICKS PORT   ->  one line: "plant US ecu US controller US listener US p50 US late PCT"
 *   (CPU per tick of each process from getrusage, from all ready to its end; p50 of the two-hop
 *   PLANT_STATE -> ECU_STATUS time at the plant; late: ticks started > 0.5 ms after their deadline)
 */
#define _GNU_SOURCE
#include <arpa/inet.h>
#include <netinet/in.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

enum { PLANT, ECU, CONTROLLER, LISTENER, ROLES };
static const char *NAMES[ROLES] = {"plant", "ecu", "controller", "listener"};
static int base_port;

static struct sockaddr_in addr(int role) {
    struct sockaddr_in a = {0};
    a.sin_family = AF_INET;
    a.sin_port = htons(base_port + role);
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    return a;
}

static void send_all(int s, int from, char kind, int tick) {
    char frame[16] = {kind};
    memcpy(frame + 1, &tick, sizeof tick);
    for (int to = 0; to < ROLES; to++) {
        if (to == from) continue;
        struct sockaddr_in a = addr(to);
        sendto(s, frame, sizeof frame, 0, (struct sockaddr *)&a, sizeof a);
    }
}

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + t.tv_nsec * 1e-9;
}

static double cpu(void) {
    struct rusage r;
    getrusage(RUSAGE_SELF, &r);
    return r.ru_utime.tv_sec + r.ru_stime.tv_sec + (r.ru_utime.tv_usec + r.ru_stime.tv_usec) * 1e-6;
}

static int cmp(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv) {
    if (argc != 3) { fprintf(stderr, "usage: cpu_floor TICKS PORT\n"); return 2; }
    int ticks = atoi(argv[1]);
    base_port = atoi(argv[2]);
    int socks[ROLES], report[2];
    for (int r = 0; r < ROLES; r++) {
        socks[r] = socket(AF_INET, SOCK_DGRAM, 0);
        struct sockaddr_in a = addr(r);
        if (bind(socks[r], (struct sockaddr *)&a, sizeof a)) { perror("bind"); return 1; }
    }
    if (pipe(report)) { perror("pipe"); return 1; }
    for (int r = ECU; r < ROLES; r++) {
        if (fork() != 0) continue;
        double c0 = cpu();
        char frame[16];
        int tick;
        for (;;) {
            if (recv(socks[r], frame, sizeof frame, 0) <= 0) continue;
            memcpy(&tick, frame + 1, sizeof tick);
            if (tick < 0) break;                     /* the plant's end */
            if (frame[0] == 'P' && r == ECU) send_all(socks[r], r, 'E', tick);
            if (frame[0] == 'P' && r == CONTROLLER) send_all(socks[r], r, 'G', tick);
        }
        double per_tick[2] = {r, (cpu() - c0) / ticks * 1e6};
        if (write(report[1], per_tick, sizeof per_tick) != sizeof per_tick) return 1;
        _exit(0);
    }
    usleep(100000);
    double c0 = cpu(), *hop = calloc(ticks, sizeof *hop), us[ROLES] = {0};
    int late = 0;
    struct timespec deadline;
    clock_gettime(CLOCK_MONOTONIC, &deadline);
    for (int k = 0; k < ticks; k++) {
        deadline.tv_nsec += 1000000;
        if (deadline.tv_nsec >= 1000000000) { deadline.tv_nsec -= 1000000000; deadline.tv_sec++; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &deadline, NULL);
        double sent = now();
        if (sent - (deadline.tv_sec + deadline.tv_nsec * 1e-9) > 0.5e-3) late++;
        send_all(socks[PLANT], PLANT, 'P', k);
        for (int answers = 0; answers < 2;) {
            char frame[16];
            if (recv(socks[PLANT], frame, sizeof frame, 0) <= 0) continue;
            answers++;
            if (frame[0] == 'E') hop[k] = now() - sent;
        }
    }
    us[PLANT] = (cpu() - c0) / ticks * 1e6;
    send_all(socks[PLANT], PLANT, 'P', -1);
    for (int i = ECU; i < ROLES; i++) {
        double per_tick[2];
        if (read(report[0], per_tick, sizeof per_tick) != sizeof per_tick) return 1;
        us[(int)per_tick[0]] = per_tick[1];
        wait(NULL);
    }
    qsort(hop, ticks, sizeof *hop, cmp);
    for (int r = 0; r < ROLES; r++) printf("%s %.1f ", NAMES[r], us[r]);
    printf("p50 %.1f late %.2f\n", hop[ticks / 2] * 1e6, 100.0 * late / ticks);
    return 0;
}
