// panocal_trigger.ino: reference firmware for the panocal trigger controller.
//
// Implements the line protocol of capture/TRIGGER_PROTOCOL.md (protocol version 1) on any
// Arduino-compatible board (Uno, Nano, Leonardo, Teensy, RP2040, ...). Flash it with the
// Arduino IDE or `arduino-cli compile --upload -b arduino:avr:uno -p /dev/ttyACM0 panocal_trigger`,
// then `panocal capture --trigger /dev/ttyACM0 ...` (or SerialTrigger("/dev/ttyACM0") in Python).
//
// The pins in TRIGGER_PINS are driven together; the rising edge (ACTIVE_HIGH) is the trigger.
// Every command line gets exactly one reply line; the only unsolicited line is "* READY" at boot.
// Pulses are timed from loop(): one command is handled per pass so that free-running pulses stay
// on schedule, except while a long reply is being written (see the protocol's electrical notes).

#include <Arduino.h>
#include <stdlib.h>
#include <string.h>

#define PROTOCOL_VERSION 1
#define FIRMWARE "panocal-trigger/1.0.0"
#define BAUD 115200

static const uint8_t TRIGGER_PINS[] = {2, 3, 4, 5};
static const uint8_t N_PINS = sizeof(TRIGGER_PINS) / sizeof(TRIGGER_PINS[0]);
static const bool ACTIVE_HIGH = true;

#define MAX_LINE 64                     // command characters without the line ending
#define MIN_PERIOD_US 1000UL
#define MAX_PERIOD_US 60000000UL
#define MIN_WIDTH_US 10UL
#define MAX_WIDTH_US 100000UL
#define DEFAULT_WIDTH_US 1000UL
#define MIN_GAP_US 10UL                 // low time between two pulses

enum ErrorCode {
  ERR_UNKNOWN = 1,                      // unknown command
  ERR_BAD_ARG = 2,                      // bad argument (count, not a number, bad tag)
  ERR_RANGE = 3,                        // out of range
  ERR_STATE = 4,                        // not in this state
  ERR_TOO_LONG = 5,                     // line too long
};

// ---- state --------------------------------------------------------------------------------------
static char line_buf[MAX_LINE + 1];
static uint8_t line_len = 0;
static bool line_overflow = false;

static uint32_t pulses = 0;             // pulse counter since power-up (wraps at 2^32)
static bool armed = false;
static uint32_t period_us = 0;          // 0: no period
static uint32_t width_us = DEFAULT_WIDTH_US;
static uint64_t last_us = 0;            // time of the last rising edge
static uint64_t next_us = 0;            // next free-running pulse
static uint64_t pulse_end_us = 0;
static bool pulse_active = false;

// ---- clock: micros() extended to 64 bits (micros() wraps every ~71.6 min) ------------------------
static uint64_t now_us() {
  static uint32_t last = 0;
  static uint32_t high = 0;
  uint32_t t = micros();
  if (t < last) high++;                 // loop() calls this far more often than once per wrap
  last = t;
  return ((uint64_t)high << 32) | t;
}

// ---- output -------------------------------------------------------------------------------------
static void set_pins(bool on) {
  uint8_t level = (on == ACTIVE_HIGH) ? HIGH : LOW;
  for (uint8_t i = 0; i < N_PINS; i++) digitalWrite(TRIGGER_PINS[i], level);
}

static void end_pulse() {
  set_pins(false);
  pulse_active = false;
}

// Start a pulse now (after the one in progress, if any); returns the time of its rising edge.
static uint64_t start_pulse() {
  if (pulse_active) {
    while (now_us() < pulse_end_us) {}
    end_pulse();
    delayMicroseconds(MIN_GAP_US);
  }
  uint64_t t = now_us();
  set_pins(true);
  pulse_active = true;
  pulse_end_us = t + width_us;
  pulses++;
  last_us = t;
  return t;
}

// ---- replies ------------------------------------------------------------------------------------
static void print_u64(uint64_t v) {
  char buf[21];
  uint8_t i = sizeof(buf) - 1;
  buf[i] = '\0';
  do {
    buf[--i] = '0' + (char)(v % 10);
    v /= 10;
  } while (v);
  Serial.print(buf + i);
}

static void end_reply(const char *tag) {
  if (tag) {
    Serial.print(' ');
    Serial.print(tag);
  }
  Serial.print('\n');
}

static void reply_error(uint8_t code, const char *message, const char *tag) {
  Serial.print("ERR ");
  Serial.print(code);
  Serial.print(' ');
  Serial.print(message);
  end_reply(tag);
}

// ---- parsing ------------------------------------------------------------------------------------
// 0: ok, ERR_BAD_ARG: not an unsigned decimal number, ERR_RANGE: does not fit in 32 bits
static uint8_t parse_u32(const char *s, uint32_t *out) {
  if (!*s) return ERR_BAD_ARG;
  uint32_t v = 0;
  bool overflow = false;
  for (; *s; s++) {
    if (*s < '0' || *s > '9') return ERR_BAD_ARG;
    uint32_t d = (uint32_t)(*s - '0');
    if (v > (0xFFFFFFFFUL - d) / 10UL) overflow = true;
    else v = v * 10UL + d;
  }
  if (overflow) return ERR_RANGE;
  *out = v;
  return 0;
}

static bool valid_tag(const char *t) {
  size_t n = strlen(t);                 // including the '#'
  if (n < 2 || n > 9) return false;
  for (size_t i = 1; i < n; i++) {
    char c = t[i];
    if (!((c >= '0' && c <= '9') || (c >= 'A' && c <= 'Z') || (c >= 'a' && c <= 'z'))) return false;
  }
  return true;
}

// ---- commands -----------------------------------------------------------------------------------
static void handle_line(char *s) {
  char *tok[5];                         // command, argument, tag, and room to notice extras
  uint8_t n = 0;
  bool too_many = false;
  for (char *p = strtok(s, " \t"); p; p = strtok(NULL, " \t")) {
    if (n < 5) tok[n++] = p;
    else too_many = true;
  }
  const char *tag = NULL;
  if (n > 0 && tok[n - 1][0] == '#' && !too_many) {
    if (!valid_tag(tok[n - 1])) {
      reply_error(ERR_BAD_ARG, "bad tag", NULL);
      return;
    }
    tag = tok[--n];
  }
  if (n == 0) {
    if (tag) reply_error(ERR_UNKNOWN, "unknown command", tag);
    return;                             // blank line: no reply
  }
  const char *cmd = tok[0];
  uint8_t nargs = n - 1;
  bool takes_arg = !strcmp(cmd, "PERIOD") || !strcmp(cmd, "WIDTH");
  bool known = takes_arg || !strcmp(cmd, "VERSION") || !strcmp(cmd, "PING") || !strcmp(cmd, "FIRE") ||
               !strcmp(cmd, "ARM") || !strcmp(cmd, "DISARM") || !strcmp(cmd, "STATUS");
  if (!known) {
    reply_error(ERR_UNKNOWN, "unknown command", tag);
    return;
  }
  if (too_many || nargs != (takes_arg ? 1 : 0)) {
    reply_error(ERR_BAD_ARG, "bad argument", tag);
    return;
  }
  uint32_t value = 0;
  if (takes_arg) {
    uint8_t err = parse_u32(tok[1], &value);
    if (err) {
      reply_error(err, err == ERR_RANGE ? "out of range" : "bad argument", tag);
      return;
    }
  }

  if (!strcmp(cmd, "VERSION")) {
    Serial.print("OK VERSION ");
    Serial.print(PROTOCOL_VERSION);
    Serial.print(' ');
    Serial.print(FIRMWARE);
    end_reply(tag);
  } else if (!strcmp(cmd, "PING")) {
    Serial.print("OK PING");
    end_reply(tag);
  } else if (!strcmp(cmd, "FIRE")) {
    uint64_t t = start_pulse();
    Serial.print("OK FIRE ");
    Serial.print(pulses);
    Serial.print(' ');
    print_u64(t);
    end_reply(tag);
  } else if (!strcmp(cmd, "ARM")) {
    if (period_us == 0) {
      reply_error(ERR_STATE, "no period set", tag);
      return;
    }
    if (!armed) {
      armed = true;
      next_us = now_us() + period_us;
    }
    Serial.print("OK ARM 1");
    end_reply(tag);
  } else if (!strcmp(cmd, "DISARM")) {
    armed = false;
    Serial.print("OK ARM 0");
    end_reply(tag);
  } else if (!strcmp(cmd, "PERIOD")) {
    if (value == 0) {
      if (armed) {
        reply_error(ERR_STATE, "disarm before clearing the period", tag);
        return;
      }
    } else if (value < MIN_PERIOD_US || value > MAX_PERIOD_US) {
      reply_error(ERR_RANGE, "period out of range 1000..60000000 us", tag);
      return;
    } else if (value <= width_us) {
      reply_error(ERR_RANGE, "period must exceed the pulse width", tag);
      return;
    }
    period_us = value;
    if (armed) next_us = now_us() + period_us;
    Serial.print("OK PERIOD ");
    Serial.print(period_us);
    end_reply(tag);
  } else if (!strcmp(cmd, "WIDTH")) {
    if (value < MIN_WIDTH_US || value > MAX_WIDTH_US) {
      reply_error(ERR_RANGE, "width out of range 10..100000 us", tag);
      return;
    }
    if (period_us && value >= period_us) {
      reply_error(ERR_RANGE, "width must be below the period", tag);
      return;
    }
    width_us = value;
    Serial.print("OK WIDTH ");
    Serial.print(width_us);
    end_reply(tag);
  } else {  // "STATUS"
    Serial.print("OK STATUS armed=");
    Serial.print(armed ? 1 : 0);
    Serial.print(" period_us=");
    Serial.print(period_us);
    Serial.print(" width_us=");
    Serial.print(width_us);
    Serial.print(" pulses=");
    Serial.print(pulses);
    Serial.print(" last_us=");
    print_u64(last_us);
    Serial.print(" now_us=");
    print_u64(now_us());
    end_reply(tag);
  }
}

// Read what has arrived; handle at most one complete line per call.
static void poll_serial() {
  while (Serial.available() > 0) {
    char c = (char)Serial.read();
    if (c == '\r') continue;
    if (c == '\n') {
      if (line_overflow) {
        reply_error(ERR_TOO_LONG, "line too long", NULL);
      } else {
        line_buf[line_len] = '\0';
        handle_line(line_buf);
      }
      line_len = 0;
      line_overflow = false;
      return;
    }
    if (line_len < MAX_LINE) line_buf[line_len++] = c;
    else line_overflow = true;
  }
}

// ---- Arduino entry points -----------------------------------------------------------------------
void setup() {
  for (uint8_t i = 0; i < N_PINS; i++) {
    pinMode(TRIGGER_PINS[i], OUTPUT);
  }
  set_pins(false);
  Serial.begin(BAUD);
  while (!Serial) {}                    // native-USB boards: wait for the host to open the port
  Serial.print("* READY ");
  Serial.print(PROTOCOL_VERSION);
  Serial.print(' ');
  Serial.print(FIRMWARE);
  Serial.print('\n');
}

void loop() {
  uint64_t t = now_us();
  if (pulse_active && t >= pulse_end_us) end_pulse();
  if (armed && t >= next_us) {
    start_pulse();
    next_us += period_us;               // drift-free schedule
    if (next_us <= t) next_us = t + period_us;   // fell behind (long reply): skip ahead
  }
  poll_serial();
}
