/* bubblebox trigger/LED box firmware — ATmega328P @ 16 MHz (Arduino Nano/Uno).
 *
 * PB1 = OC1A camera trigger, PB2 = OC1B LED strobe. Timer1 runs free in normal mode at clk/8 (0.5 us ticks);
 * its overflow extends it to a 32-bit time base. Each output's edges are produced by the output compare unit in
 * toggle mode, so edges have no software jitter: the compare ISR of a channel runs after its edge and arms the
 * next one (OCR1x = low 16 bits of the edge time). Edges more than ~20 ms away are reached through wake-up
 * compares with the output disconnected (pin held at its level by PORTB). Everything else (UART lines, commands,
 * EEPROM) runs in the main loop, which is watched by the watchdog.
 */
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <string.h>

#include "avr_mcu_section.h"
#include "bb_cmd.h"
#include "bb_num.h"
#include "bb_protocol.h"
#include "bb_sched.h"

AVR_MCU(F_CPU, "atmega328p");

#define PIN_TRIG PB1
#define PIN_LED PB2
#define NEAR_TICKS 40000L     /* arm the toggle directly when the edge is at most 20 ms away */
#define WAKE_TICKS 32768U     /* otherwise wake up again in ~16 ms */
#define MIN_LEAD_TICKS 8      /* an edge closer than this to "now" cannot be armed safely */

static bb_sched_t S;
static bb_cmd_t C;
static volatile uint16_t ovf_hi;
static volatile uint8_t final_edge[2];
static volatile uint8_t late_edge;
static uint8_t mcusr_at_boot __attribute__((section(".noinit")));

/* Watchdog off as early as possible: after a watchdog reset it stays armed with the shortest timeout. */
void early_init(void) __attribute__((naked, used, section(".init3")));
void early_init(void)
{
    mcusr_at_boot = MCUSR;
    MCUSR = 0;
    wdt_disable();
    PORTB &= (uint8_t)~(_BV(PIN_TRIG) | _BV(PIN_LED));   /* boot state: trigger low, LEDs off */
    DDRB |= _BV(PIN_TRIG) | _BV(PIN_LED);
}

/* ---- UART ----
 * Receive: the ISR stores bytes in a ring the main loop parses. When the ring is full (or the UART overran),
 * the line it hit and every following byte is discarded until the input pauses at a line end; the lines lost are
 * counted (rx_lines numbers every non-empty line, lost ones included) and reported as one -363 naming them. A
 * '\n' written at rx_mark closes the truncated line, so its head is never executed or joined to the next line.
 * With SYST:COMM:SER:PACE XON the ISR sends XOFF at BB_XOFF_LEVEL bytes waiting and the main loop XON again at
 * BB_XON_LEVEL. Transmit: a ring drained by the UDRE interrupt, which sends a pending XON/XOFF first. */
#define RX_MASK (BB_RX_SIZE - 1)
#define TX_SIZE 32
#define XON 0x11
#define XOFF 0x13
#if BB_RX_SIZE != 256
#error "the receive ring relies on uint8_t index wrap-around"
#endif
static volatile uint8_t rx_buf[BB_RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t rx_drop, rx_inline, rx_mark_valid, rx_mark, rx_activity, rx_xoff;
static volatile uint32_t rx_lines, lost_first, lost_last;
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail, tx_ctrl;

static void tx_kick(void) { UCSR0B |= _BV(UDRIE0); }

ISR(USART_RX_vect)
{
    uint8_t st = UCSR0A;
    uint8_t b = UDR0;
    uint8_t term = (b == '\n' || b == '\r');
    rx_activity = 1;
    if (rx_drop) {
        if (!term) rx_inline = 1;
        else if (rx_inline) { rx_inline = 0; lost_last = ++rx_lines; }
        return;
    }
    uint8_t used = (uint8_t)(rx_head - rx_tail);
    if ((st & _BV(DOR0)) || used >= BB_RX_SIZE - 2) {
        if (term && !rx_inline && !(st & _BV(DOR0))) return;    /* an empty line: nothing lost */
        lost_first = lost_last = rx_lines + 1;
        rx_drop = 1;
        rx_buf[rx_head] = '\n';                                 /* the slot kept free for this */
        rx_mark = rx_head;
        rx_mark_valid = 1;
        rx_head++;
        if (term) { rx_inline = 0; rx_lines++; }
        else rx_inline = 1;
        return;
    }
    if (term) { if (rx_inline) rx_lines++; rx_inline = 0; }
    else rx_inline = 1;
    rx_buf[rx_head++] = b;
    if (C.pace && !rx_xoff && used + 1 >= BB_XOFF_LEVEL) { rx_xoff = 1; tx_ctrl = XOFF; tx_kick(); }
}

ISR(USART_UDRE_vect)
{
    if (tx_ctrl) { UDR0 = tx_ctrl; tx_ctrl = 0; return; }
    if (tx_head != tx_tail) { UDR0 = tx_buf[tx_tail]; tx_tail = (uint8_t)((tx_tail + 1) % TX_SIZE); }
    else UCSR0B &= (uint8_t)~_BV(UDRIE0);
}

static void uart_init(void)
{
    uint16_t ubrr = (uint16_t)((F_CPU / 8 / BB_BAUD) - 1);   /* U2X: 115200 -> 16 (2.1% error, fine) */
    UBRR0H = (uint8_t)(ubrr >> 8);
    UBRR0L = (uint8_t)ubrr;
    UCSR0A = _BV(U2X0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

static void uart_putc(char ch)
{
    uint8_t n = (uint8_t)((tx_head + 1) % TX_SIZE);
    while (n == tx_tail) wdt_reset();
    tx_buf[tx_head] = (uint8_t)ch;
    cli();
    tx_head = n;
    tx_kick();
    sei();
}

static void uart_puts(const char *s) { while (*s) uart_putc(*s++); }
static void uart_line(const char *s) { uart_puts(s); uart_putc('\n'); }

/* next received byte, or -1; *mark = 1 for the '\n' closing a truncated line */
static int16_t uart_getc(uint8_t *mark)
{
    int16_t r = -1;
    *mark = 0;
    cli();
    if (rx_tail != rx_head) {
        if (rx_mark_valid && rx_tail == rx_mark) { *mark = 1; rx_mark_valid = 0; }
        r = rx_buf[rx_tail++];
    }
    if (rx_xoff && (uint8_t)(rx_head - rx_tail) <= BB_XON_LEVEL) { rx_xoff = 0; tx_ctrl = XON; tx_kick(); }
    sei();
    return r;
}

void bb_plat_write(const char *s) { uart_puts(s); }

/* ---- time base ---- */
ISR(TIMER1_OVF_vect) { ovf_hi++; }

/* 32-bit extended time; interrupts must be disabled. */
static uint32_t now32(void)
{
    uint16_t lo = TCNT1;
    uint16_t hi = ovf_hi;
    if ((TIFR1 & _BV(TOV1)) && lo < 0x8000) hi++;
    return ((uint32_t)hi << 16) | lo;
}

/* ---- output compare channels ---- */
static void set_com(uint8_t ch, uint8_t toggle)
{
    if (ch == 0) TCCR1A = (uint8_t)((TCCR1A & ~(_BV(COM1A1) | _BV(COM1A0))) | (toggle ? _BV(COM1A0) : 0));
    else TCCR1A = (uint8_t)((TCCR1A & ~(_BV(COM1B1) | _BV(COM1B0))) | (toggle ? _BV(COM1B0) : 0));
}

static void hold_level(uint8_t ch, uint8_t level)
{
    uint8_t m = ch ? _BV(PIN_LED) : _BV(PIN_TRIG);
    if (level) PORTB |= m; else PORTB &= (uint8_t)~m;
}

static void set_ocr(uint8_t ch, uint16_t v) { if (ch == 0) OCR1A = v; else OCR1B = v; }

/* Never write TIFR1 here: simavr 1.6 clears every pending Timer1 flag on any TIFR1 write (it would lose the
 * other channel's compare and the overflow). A stale compare flag is harmless: channel_isr() checks the time. */
static void irq_enable(uint8_t ch, uint8_t on)
{
    uint8_t ie = ch ? _BV(OCIE1B) : _BV(OCIE1A);
    if (on) TIMSK1 |= ie; else TIMSK1 &= (uint8_t)~ie;
}

/* Drive both outputs low and stop: used when an edge could not be armed in time (never by design). */
static volatile int32_t late_by;     /* ticks, for the -310 message */
static volatile uint8_t late_ch;
static void emergency_stop(void)
{
    TCCR1A = 0;
    PORTB &= (uint8_t)~(_BV(PIN_TRIG) | _BV(PIN_LED));
    irq_enable(0, 0);
    irq_enable(1, 0);
    S.ch[0].state = S.ch[1].state = BB_CH_IDLE;
    S.ended = 1;
    if (S.running) { S.running = 0; S.ev_done = 1; }
    late_edge = 1;
}

/* Arm channel ch for its next edge at S.ch[ch].t (interrupts disabled). */
static void arm(uint8_t ch)
{
    bb_chan_t *c = &S.ch[ch];
    if (c->state != BB_CH_ARMED) {
        set_com(ch, 0);
        hold_level(ch, 0);
        irq_enable(ch, 0);
        return;
    }
    uint32_t now = now32();
    int32_t d = bb_tdiff(c->t, now);
    if (d < MIN_LEAD_TICKS) { late_by = d; late_ch = ch; emergency_stop(); return; }
    if (d <= NEAR_TICKS) {
        set_ocr(ch, (uint16_t)c->t);
        set_com(ch, 1);
        final_edge[ch] = 1;
    } else {
        /* pin keeps its present level (the level before the next edge) while disconnected */
        hold_level(ch, !c->level);
        set_com(ch, 0);
        set_ocr(ch, (uint16_t)(now + WAKE_TICKS));
        final_edge[ch] = 0;
    }
    irq_enable(ch, 1);
}

static void channel_isr(uint8_t ch)
{
    /* a wake-up compare, or a stale flag from before the channel was armed: the edge is still ahead */
    if (!final_edge[ch] || bb_tdiff(now32(), S.ch[ch].t) < 0) { arm(ch); return; }
    bb_sched_edge_done(&S, ch);
    S.ch[ch].rearm = 0;
    arm(ch);
    bb_sched_plan(&S);                /* after arming: the next edge may be only the minimum gap away */
    uint8_t o = (uint8_t)(1 - ch);
    if (S.ch[o].rearm) { S.ch[o].rearm = 0; arm(o); }
}

ISR(TIMER1_COMPA_vect) { channel_isr(0); }
ISR(TIMER1_COMPB_vect) { channel_isr(1); }

/* ---- platform hooks of the command layer ---- */
static uint8_t sreg_saved;
void bb_plat_lock(void) { sreg_saved = SREG; cli(); }
void bb_plat_unlock(void) { SREG = sreg_saved; }
uint32_t bb_plat_now(void) { return now32(); }

void bb_plat_start(void)
{
    cli();
    /* both outputs low and their compare latches cleared before the first toggle */
    TCCR1A = 0;
    PORTB &= (uint8_t)~(_BV(PIN_TRIG) | _BV(PIN_LED));
    /* drop stale compare flags; account for a pending overflow first (the write clears it too) */
    if (TIFR1 & _BV(TOV1)) ovf_hi++;
    TIFR1 = _BV(OCF1A) | _BV(OCF1B) | _BV(TOV1);
    bb_sched_start(&S, now32());
    S.ch[0].rearm = S.ch[1].rearm = 0;
    arm(0);
    arm(1);
    sei();
}

/* the image lives at EEPROM address 0 (no .eeprom section: a fresh chip reads as erased) */
#define ee_image (*(bb_ee_image_t *)0)

int16_t bb_plat_save(const bb_settings_t *s)
{
    bb_ee_image_t img, back;
    bb_ee_pack(&img, s);
    const uint8_t *p = (const uint8_t *)&img;
    for (uint16_t i = 0; i < sizeof img; i++) {   /* byte by byte so the watchdog is fed (3.4 ms/byte) */
        eeprom_update_byte((uint8_t *)&ee_image + i, p[i]);
        wdt_reset();
    }
    eeprom_read_block(&back, &ee_image, sizeof back);
    return memcmp(&img, &back, sizeof img) ? BB_E_STORAGE_FAULT : 0;
}

void bb_plat_wait_opc(void)
{
    /* at most a few frame periods (1 Hz is the slowest rate) */
    uint32_t t0;
    cli(); t0 = now32(); sei();
    for (;;) {
        uint8_t busy;
        uint32_t now;
        cli();
        busy = S.running && (S.pending_dirty || S.stop_req || S.flash_req);
        now = now32();
        sei();
        if (!busy || bb_tdiff(now, t0) > (int32_t)(3 * BB_TICKS_PER_S)) return;
        wdt_reset();
    }
}

/* ---- main loop ---- */
static char line[BB_MAX_LINE + 1];

static void event_line(const char *name, uint32_t n)
{
    char num[12];
    if (!C.events) return;
    uart_putc('!');
    uart_puts(name);
    uart_putc(' ');
    uart_line(bb_format_fixed(num, n, 0));
}

static void poll_events(void)
{
    uint8_t fl, fe, dn, late;
    uint32_t fs, fend, cnt;
    cli();
    fl = S.ev_flash; fe = S.ev_flashend; dn = S.ev_done; late = late_edge;
    S.ev_flash = S.ev_flashend = S.ev_done = 0; late_edge = 0;
    fs = S.flash_start_frame; fend = S.flash_end_frame; cnt = S.count;
    sei();
    if (late) {   /* "late edge ch1 -191": channel and ticks between the edge and the arming */
        char d[32], *p = d;
        strcpy_P(p, PSTR("late edge ch"));
        p += strlen(p);
        *p++ = (char)('0' + late_ch);
        *p++ = ' ';
        bb_format_fixed(p, late_by, 0);
        bb_cmd_push_error(&C, BB_E_SYSTEM_ERROR, d);
    }
    if (fl) event_line("FLASH", fs);
    if (fe) event_line("FLASHEND", fend);
    if (dn) event_line("DONE", cnt);
}

/* "lines 12-812" / "line 12" + suffix */
static void line_detail(char *d, uint32_t a, uint32_t b, const char *suffix_P)
{
    char num[24];
    strcpy_P(d, a == b ? PSTR("line ") : PSTR("lines "));
    strcat(d, bb_format_fixed(num, a, 0));
    if (a != b) { strcat(d, "-"); strcat(d, bb_format_fixed(num, b, 0)); }
    strcat_P(d, suffix_P);
}

/* End the discarding after an overrun once the input has paused for QUIET_TICKS at a line end; queue the -363
 * that names the lost lines. Called with the receive ring empty (the truncated line's mark consumed). */
#define QUIET_TICKS 4000      /* 2 ms: about 23 character times */
static uint32_t quiet_since;
static uint32_t resume_line;
static uint8_t resync;

static void poll_drop(void)
{
    uint8_t act, drop, inl;
    uint32_t now, a = 0, b = 0;
    cli();
    act = rx_activity; rx_activity = 0; drop = rx_drop; inl = rx_inline; now = now32();
    sei();
    if (act) quiet_since = now;
    if (!drop || inl || bb_tdiff(now, quiet_since) < QUIET_TICKS) return;
    cli();
    if (rx_tail == rx_head && !rx_inline) { rx_drop = 0; a = lost_first; b = lost_last; }
    sei();
    if (!a) return;
    char d[BB_DETAIL_MAX];
    line_detail(d, a, b, PSTR(" lost"));
    bb_cmd_push_error(&C, BB_E_INPUT_BUFFER_OVERRUN, d);
    resume_line = b + 1;
    resync = 1;
}

uint8_t bb_plat_selftest(void)
{
    uint8_t v = 0;
    uint16_t t0 = TCNT1;
    for (volatile uint8_t i = 0; i < 50; i++) {}
    if (TCNT1 == t0) v |= 1;
    bb_ee_image_t img;
    bb_settings_t s;
    eeprom_read_block(&img, &ee_image, sizeof img);
    if (bb_ee_unpack(&img, &s) < 0) v |= 4;
    return v;
}

int main(void)
{
    bb_sched_init(&S);
    bb_cmd_init(&C, &S);

    bb_ee_image_t img;
    eeprom_read_block(&img, &ee_image, sizeof img);
    int ee = bb_ee_unpack(&img, &S.pending);
    S.active = S.pending;

    TCCR1A = 0;
    TCCR1B = _BV(CS11);          /* normal mode, clk/8 */
    TIMSK1 = _BV(TOIE1);
    uart_init();
    wdt_enable(WDTO_500MS);

    /* no boot line on the wire (it would be read as the reply to a host's next query): PON bit + -500 */
    uint8_t r = mcusr_at_boot;
    char d[BB_DETAIL_MAX];
    strcpy_P(d, PSTR("reset="));
    strcat_P(d, (r & _BV(WDRF)) ? PSTR("WDT") : (r & _BV(BORF)) ? PSTR("BOR") : (r & _BV(EXTRF)) ? PSTR("EXT")
                : (r & _BV(PORF)) ? PSTR("POR") : PSTR("NONE"));
    strcat_P(d, PSTR(" cfg="));
    strcat_P(d, ee == 0 ? PSTR("EEPROM") : ee > 0 ? PSTR("DEFAULT") : PSTR("CRCERR"));
    bb_cmd_push_error(&C, BB_E_POWER_ON, d);
    if (ee < 0) { strcpy_P(d, PSTR("EEPROM CRC, defaults loaded")); bb_cmd_push_error(&C, BB_E_CONFIGURATION_MEMORY_LOST, d); }
    sei();

    uint8_t n = 0, too_long = 0, lost = 0;
    set_sleep_mode(SLEEP_MODE_IDLE);
    for (;;) {
        wdt_reset();
        uint8_t mark;
        int16_t ch = uart_getc(&mark);
        if (ch < 0) {
            poll_events();
            bb_cmd_poll(&C);
            poll_drop();
            cli();
            if (!C.pace && rx_xoff) { rx_xoff = 0; tx_ctrl = XON; tx_kick(); }
            if (rx_tail == rx_head && !rx_drop) { sleep_enable(); sei(); sleep_cpu(); sleep_disable(); }
            sei();
            continue;
        }
        if (mark) lost = 1;
        if (ch == '\n' || ch == '\r') {
            if (n || too_long || lost) {
                if (resync) { C.line_no = resume_line; resync = 0; }
                else C.line_no++;
            }
            if (lost) {
                /* the truncated line (lost_first): reported with the rest once the input pauses */
            } else if (too_long) {
                char dd[BB_DETAIL_MAX];
                line_detail(dd, C.line_no, C.line_no, PSTR(" too long"));
                bb_cmd_push_error(&C, BB_E_INPUT_BUFFER_OVERRUN, dd);
            } else if (n) {
                line[n] = 0;
                bb_cmd_line(&C, line);
            }
            n = 0;
            too_long = 0;
            lost = 0;
            continue;
        }
        if (n >= BB_MAX_LINE) { too_long = 1; continue; }
        line[n++] = ch ? (char)ch : (char)0x7f;   /* a NUL byte must not end the string early */
    }
}
