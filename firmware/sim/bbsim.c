/* bbsim — run the bubblebox firmware ELF in simavr, bridge its UART to a pty, log output pin edges.
 *
 *   bbsim FIRMWARE.elf --edges EDGES.csv [--realtime] [--eeprom FILE] [--speed X]
 *
 * stdout: first line "PTY /dev/pts/N" once the UART bridge is up (the pty's own name, never a symlink).
 * EDGES.csv: "cycle,pin,level" header, then one line per change
 * of PB1 (OC1A, camera trigger) or PB2 (OC1B, LED strobe).
 * Signals: SIGTERM/SIGINT exit cleanly (CSV flushed, EEPROM file written); SIGUSR1 resets the MCU like a DTR
 * pulse on an Arduino (EEPROM kept); SIGUSR2 toggles between real-time throttling and full speed.
 * XON/XOFF from the firmware is honoured when the host has IXON set on the pty (see uart_out_hook).
 * Timer-driven edges are reported at the Timer1 clock edge that produced them: simavr notices an output
 * compare match only after the instruction in flight has finished (up to a few cycles late), while the real
 * output compare unit switches the pin exactly on the prescaled timer clock.
 */
#define _GNU_SOURCE
#include <errno.h>

#include <fcntl.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_io.h"
#include "avr_ioport.h"
#include "avr_timer.h"
#include "avr_eeprom.h"
#include "avr_uart.h"
#include <pty.h>
#include <termios.h>

static volatile sig_atomic_t g_stop, g_reset, g_toggle_speed;
static FILE *g_csv;
static avr_t *g_avr;
static avr_timer_t *g_timer1;
static int g_level[2] = {0, 0};
static int g_pending_timer[2];   /* the next change of this pin comes from the output compare unit */
static double g_speed;           /* simulated seconds per wall second; 0 = unthrottled */
static double g_speed_wanted;
static uint64_t g_edges;

static void on_signal(int sig)
{
    if (sig == SIGUSR1) g_reset = 1;
    else if (sig == SIGUSR2) g_toggle_speed = 1;
    else g_stop = 1;
}

static double wall_now(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + ts.tv_nsec * 1e-9;
}

/* Cycle of the Timer1 clock edge at or before `c` (prescaler 8, grid anchored at the last overflow). */
static avr_cycle_count_t timer_grid(avr_cycle_count_t c)
{
    if (!g_timer1 || !g_timer1->cs_div_value) return c;
    uint64_t div = g_timer1->cs_div_value;   /* the prescaler divisor itself in simavr 1.6 */
    uint64_t base = g_timer1->tov_base;
    if (c < base) return c;
    return c - ((c - base) % div);
}

static void comp_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)value;
    g_pending_timer[(intptr_t)param] = 1;
}

static void pin_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    int i = (int)(intptr_t)param;
    int level = value & 1;
    avr_cycle_count_t c = g_avr->cycle;
    if (g_pending_timer[i]) { c = timer_grid(c); g_pending_timer[i] = 0; }
    if (level == g_level[i]) return;
    g_level[i] = level;
    g_edges++;
    fprintf(g_csv, "%llu,%s,%d\n", (unsigned long long)c, i ? "PB2" : "PB1", level);
}

/* A periodic no-op event bounds simavr's jumps over sleep, so throttling and UART input stay fine-grained. */
#define TICK_CYCLES 1600
static avr_cycle_count_t tick_cb(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr; (void)param;
    return when + TICK_CYCLES;
}

/* simavr calls this when the MCU sleeps; we do our own throttling in the main loop. */
static void sleep_hook(avr_t *avr, avr_cycle_count_t how_long) { (void)avr; (void)how_long; }

static avr_timer_t *find_timer1(avr_t *avr)
{
    avr_irq_t *irq = avr_io_getirq(avr, AVR_IOCTL_TIMER_GETIRQ('1'), TIMER_IRQ_OUT_COMP);
    for (avr_io_t *io = avr->io_port; io; io = io->next)
        if (io->irq && irq >= io->irq && irq < io->irq + io->irq_count && !strcmp(io->kind, "timer"))
            return (avr_timer_t *)io;
    return NULL;
}

/* ---- UART <-> pty bridge ----
 * Our own instead of libsimavrparts' uart_pty, whose simavr 1.6 version (a) makes a fixed /tmp/simavr-uart0
 * symlink (parallel runs fight over it), (b) ends its thread when a signal interrupts select(), and (c) can
 * deadlock for good with a partly consumed read buffer (seen under a 10 kB line), and has no back-pressure.
 * Here everything runs in the simulation thread: input is handed to the UART only when its receive fifo is
 * nearly empty (the rest waits in a 1 MB buffer, nothing is dropped), output is buffered until written. */
static int g_master = -1;
static char g_slave_name[128];
static uint8_t *g_in;                 /* host -> MCU bytes read from the pty, not yet given to the UART */
static size_t g_in_len, g_in_pos, g_in_cap = 1 << 20;
static uint8_t *g_out;
static size_t g_out_len, g_out_cap = 1 << 20;
static avr_irq_t *g_uart_in;
static avr_uart_t *g_uart0;
static uint64_t g_out_dropped;
static int g_slave = -1;
static int g_xoff;                    /* the MCU sent XOFF: hold host input back */

/* Like a USB-serial chip with XON/XOFF in hardware (FTDI): when the host enabled IXON on the port, an XOFF from
 * the MCU stops the bytes towards it within a few characters; the XON/XOFF bytes still reach the host. */
static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    if (value == 0x13 || value == 0x11) {
        struct termios tio;
        int ixon = g_slave >= 0 && tcgetattr(g_slave, &tio) == 0 && (tio.c_iflag & IXON);
        g_xoff = ixon && value == 0x13;
    }
    if (g_out_len < g_out_cap) g_out[g_out_len++] = (uint8_t)value;
    else g_out_dropped++;
}

static int bridge_init(avr_t *avr)
{
    int slave;
    if (openpty(&g_master, &slave, g_slave_name, NULL, NULL) < 0) return -1;
    struct termios tio;
    tcgetattr(slave, &tio);
    cfmakeraw(&tio);
    tcsetattr(slave, TCSANOW, &tio);   /* the slave stays open (by us) so its raw settings persist */
    g_slave = slave;
    fcntl(g_master, F_SETFL, fcntl(g_master, F_GETFL) | O_NONBLOCK);
    g_out = malloc(g_out_cap);
    g_in = malloc(g_in_cap);
    uint32_t f = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &f);
    f &= ~AVR_UART_FLAG_STDIO;
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &f);
    g_uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out_hook, NULL);
    for (avr_io_t *io = avr->io_port; io; io = io->next)
        if (!strcmp(io->kind, "uart") && ((avr_uart_t *)io)->name == '0') g_uart0 = (avr_uart_t *)io;
    return g_out && g_uart_in && g_uart0 ? 0 : -1;
}

static void bridge_poll(void)
{
    if (g_out_len) {
        ssize_t n = write(g_master, g_out, g_out_len);
        if (n > 0) { memmove(g_out, g_out + n, g_out_len - (size_t)n); g_out_len -= (size_t)n; }
    }
    /* drain the pty eagerly: Linux drops pty input beyond its ~4 kB buffer when the reader lags */
    if (g_in_pos == g_in_len) g_in_pos = g_in_len = 0;
    else if (g_in_pos > g_in_cap / 2) { memmove(g_in, g_in + g_in_pos, g_in_len - g_in_pos); g_in_len -= g_in_pos; g_in_pos = 0; }
    if (g_in_len < g_in_cap) {
        ssize_t n = read(g_master, g_in + g_in_len, g_in_cap - g_in_len);
        if (n > 0) g_in_len += (size_t)n;
    }
    /* a few bytes waiting in the UART at most: it delivers them to the firmware at the baud rate */
    while (!g_xoff && g_in_pos < g_in_len && ((g_uart0->input.write - g_uart0->input.read) & 63) < 8)
        avr_raise_irq(g_uart_in, g_in[g_in_pos++]);
}

static int eeprom_io(avr_t *avr, const char *path, int save)
{
    avr_eeprom_desc_t d = {.ee = NULL, .offset = 0, .size = 1024};
    static uint8_t buf[1024];
    if (save) {
        d.ee = buf;
        /* simavr 1.6 answers -1 on success too (no module claims the ioctl), -2 on a bad argument */
        if (avr_ioctl(avr, AVR_IOCTL_EEPROM_GET, &d) == -2) return -1;
        char tmp[4096];
        snprintf(tmp, sizeof tmp, "%s.tmp%d", path, (int)getpid());
        int fd = open(tmp, O_WRONLY | O_CREAT | O_TRUNC, 0644);
        if (fd < 0) return -1;
        ssize_t n = write(fd, d.ee, d.size);
        if (n != (ssize_t)d.size || fsync(fd) || close(fd)) { unlink(tmp); return -1; }
        return rename(tmp, path);
    }
    int fd = open(path, O_RDONLY);
    if (fd < 0) return errno == ENOENT ? 0 : -1;   /* no file yet: blank (erased) EEPROM */
    ssize_t n = read(fd, buf, sizeof buf);
    close(fd);
    if (n != 1024) { fprintf(stderr, "bbsim: %s: expected 1024 bytes of EEPROM, got %zd\n", path, n); return -1; }
    d.ee = buf;
    return avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &d) == -2 ? -1 : 0;
}

static void usage(void)
{
    fprintf(stderr, "usage: bbsim FIRMWARE.elf --edges EDGES.csv [--realtime | --speed X] [--eeprom FILE]\n");
    exit(2);
}

int main(int argc, char **argv)
{
    const char *elf = NULL, *edges = NULL, *eeprom = NULL;
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--edges") && i + 1 < argc) edges = argv[++i];
        else if (!strcmp(argv[i], "--eeprom") && i + 1 < argc) eeprom = argv[++i];
        else if (!strcmp(argv[i], "--realtime")) g_speed = 1.0;
        else if (!strcmp(argv[i], "--speed") && i + 1 < argc) g_speed = atof(argv[++i]);
        else if (!strcmp(argv[i], "-h") || !strcmp(argv[i], "--help")) usage();
        else if (argv[i][0] != '-' && !elf) elf = argv[i];
        else usage();
    }
    if (!elf || !edges) usage();
    g_speed_wanted = g_speed > 0 ? g_speed : 1.0;

    /* simavr prints chatter on stdout; stdout belongs to our PTY line alone */
    fflush(stdout);
    int out_fd = dup(1);
    dup2(2, 1);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw)) { fprintf(stderr, "bbsim: cannot read firmware %s\n", elf); return 2; }
    if (!fw.mmcu[0]) strcpy(fw.mmcu, "atmega328p");
    if (!fw.frequency) fw.frequency = 16000000;
    g_avr = avr_make_mcu_by_name(fw.mmcu);
    if (!g_avr) { fprintf(stderr, "bbsim: unknown MCU %s\n", fw.mmcu); return 2; }
    avr_init(g_avr);
    avr_load_firmware(g_avr, &fw);
    g_avr->log = LOG_ERROR;
    g_avr->sleep = sleep_hook;
    if (eeprom && eeprom_io(g_avr, eeprom, 0)) { fprintf(stderr, "bbsim: cannot load EEPROM %s\n", eeprom); return 2; }

    g_csv = fopen(edges, "w");
    if (!g_csv) { fprintf(stderr, "bbsim: cannot write %s: %s\n", edges, strerror(errno)); return 2; }
    setvbuf(g_csv, NULL, _IOFBF, 1 << 16);
    fprintf(g_csv, "cycle,pin,level\n");

    g_timer1 = find_timer1(g_avr);
    for (int i = 0; i < 2; i++) {
        avr_irq_t *pin = avr_io_getirq(g_avr, AVR_IOCTL_IOPORT_GETIRQ('B'), IOPORT_IRQ_PIN1 + i);
        avr_irq_t *comp = avr_io_getirq(g_avr, AVR_IOCTL_TIMER_GETIRQ('1'), TIMER_IRQ_OUT_COMP + i);
        avr_irq_register_notify(comp, comp_hook, (void *)(intptr_t)i);
        avr_irq_register_notify(pin, pin_hook, (void *)(intptr_t)i);
    }

    if (bridge_init(g_avr)) { fprintf(stderr, "bbsim: cannot create the pty bridge: %s\n", strerror(errno)); return 2; }

    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGUSR1, &sa, NULL);
    sigaction(SIGUSR2, &sa, NULL);
    signal(SIGPIPE, SIG_IGN);
    dprintf(out_fd, "PTY %s\n", g_slave_name);
    close(out_fd);


    avr_cycle_timer_register(g_avr, TICK_CYCLES, tick_cb, NULL);
    double hz = fw.frequency;
    double wall0 = wall_now(), last_flush = wall0;
    avr_cycle_count_t cyc0 = g_avr->cycle;
    int rc = 0;
    while (!g_stop) {
        avr_cycle_count_t c_end = g_avr->cycle + TICK_CYCLES;
        for (int k = 0; k < 4096 && g_avr->cycle < c_end; k++) {
            int st = avr_run(g_avr);
            if (st == cpu_Done || st == cpu_Crashed) { rc = st == cpu_Crashed ? 3 : 0; g_stop = 1; break; }
        }
        bridge_poll();
        if (g_reset) {
            g_reset = 0;
            avr_reset(g_avr);    /* EEPROM content survives, as on the real chip */
            g_xoff = 0;
            avr_cycle_timer_register(g_avr, TICK_CYCLES, tick_cb, NULL);
        }
        if (g_toggle_speed) {
            g_toggle_speed = 0;
            g_speed = g_speed > 0 ? 0 : g_speed_wanted;
            wall0 = wall_now();
            cyc0 = g_avr->cycle;
        }
        double now = wall_now();
        if (g_speed > 0) {
            double ahead = (g_avr->cycle - cyc0) / hz / g_speed - (now - wall0);
            if (ahead > 0.0005) { usleep((useconds_t)((ahead > 0.005 ? 0.005 : ahead) * 1e6)); now = wall_now(); }
            else if (ahead < -0.5) { wall0 = now; cyc0 = g_avr->cycle; }   /* can't keep up: don't burst */
        }
        if (now - last_flush > 0.05) { fflush(g_csv); last_flush = now; }
    }
    fflush(g_csv);
    fclose(g_csv);
    if (eeprom && eeprom_io(g_avr, eeprom, 1)) { fprintf(stderr, "bbsim: cannot save EEPROM %s\n", eeprom); rc = 2; }
    fprintf(stderr, "bbsim: %llu cycles (%.3f s simulated), %llu edges\n",
            (unsigned long long)g_avr->cycle, g_avr->cycle / hz, (unsigned long long)g_edges);
    for (int i = 0; i < 50 && g_out_len; i++) { bridge_poll(); usleep(2000); }   /* last replies out */
    fprintf(stderr, "bbsim: bridge in %zu/%zu uart fifo %u/%u out %zu\n", g_in_pos, g_in_len, g_uart0->input.read, g_uart0->input.write, g_out_len);
    if (g_out_dropped) fprintf(stderr, "bbsim: %llu output bytes dropped (host not reading)\n", (unsigned long long)g_out_dropped);
    _exit(rc);
}
