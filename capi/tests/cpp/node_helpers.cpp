// Checks lmsc_node.hpp without an engine (capi/tests/cpp_example.rs builds and runs it): the anytime
// scale sequence for known latencies, scales the models lack being skipped, and borrow_cloud's view.
// Prints each failed check and exits 1.

#include "lmsc_node.hpp"

#include <cstdio>
#include <string>
#include <vector>

namespace {

int failures = 0;

void expect(bool ok, const char* what) {
  if (!ok) {
    std::printf("FAIL: %s\n", what);
    ++failures;
  }
}

// After record(scale, ms), the next scale must be `want`.
void step(lmsc::AnytimeScale& a, double ms, uint32_t want, const char* what) {
  a.record(a.next(), ms);
  if (a.next() != want) {
    std::printf("FAIL: %s: next scale 1:%u, expected 1:%u\n", what, a.next(), want);
    ++failures;
  }
}

struct Field {
  std::string name;
  uint32_t offset;
  uint8_t datatype;
  uint32_t count;
};
struct Cloud {
  uint32_t height = 2, width = 3;
  std::vector<Field> fields{{"x", 0, LMSC_FLOAT32, 1}, {"ring", 20, LMSC_UINT16, 1}};
  bool is_bigendian = true;
  uint32_t point_step = 32, row_step = 96;
  std::vector<uint8_t> data = std::vector<uint8_t>(192);
  bool is_dense = false;
};

}  // namespace

int main() {
  {
    lmsc::AnytimeScale a(0xF, 10.0);  // every scale, a 10 ms deadline
    expect(a.next() == 8, "starts at the coarsest scale, 1:8");
    step(a, 2, 4, "1:8 took 2 ms: 1:4 unseen, estimated 6 ms, fits");
    step(a, 3, 2, "1:4 took 3 ms: 1:2 estimated 9 ms, fits");
    step(a, 8, 2, "1:2 took 8 ms: 1:1 estimated 24 ms, stays");
    step(a, 12, 4, "1:2 took 12 ms: missed, one coarser");
    step(a, 3, 4, "1:4 took 3 ms: 1:2 last took 12 ms, stays");
    step(a, 11, 8, "1:4 took 11 ms: missed, one coarser");
    step(a, 50, 8, "1:8 missed: nothing coarser, stays");
  }
  {
    // The fade (anytime.rs runs the same sequence): 1:2's missed 12 ms shrinks 2% per scan at 1:4 and
    // fits the 10 ms deadline again after 10 scans.
    lmsc::AnytimeScale a(0xF, 10.0);
    step(a, 2, 4, "fade: 1:8 -> 1:4");
    step(a, 3, 2, "fade: 1:4 -> 1:2");
    step(a, 12, 4, "fade: 1:2 missed -> 1:4");
    int scans = 0;
    while (a.next() == 4 && scans < 100) {
      a.record(4, 3);
      ++scans;
    }
    expect(scans == 10 && a.next() == 2, "fade: 1:2 is tried again after 10 scans at 1:4");
  }
  {
    lmsc::AnytimeScale a(0x1 | 0x4 | 0x8, 10.0);  // no 1:2
    step(a, 1, 4, "no 1:2: 1:8 -> 1:4");
    step(a, 1, 1, "no 1:2: 1:4 -> 1:1, skipping 1:2");
    step(a, 20, 4, "no 1:2: 1:1 missed -> 1:4, skipping 1:2");
  }
  {
    lmsc::AnytimeScale a(0x1, 1.0);  // 1:1 only
    expect(a.next() == 1, "1:1 only: starts at 1:1");
    step(a, 100, 1, "1:1 only: a miss has nowhere coarser to go");
  }
  bool threw = false;
  try {
    lmsc::AnytimeScale a(0, 10.0);
  } catch (const std::runtime_error&) {
    threw = true;
  }
  expect(threw, "an empty scale mask is refused");
  expect(!lmsc::offers(0xF, 3) && !lmsc::offers(0xF, 16) && lmsc::offers(0x8, 8) && !lmsc::offers(0x8, 4),
         "offers: only 1, 2, 4, 8, and only when in the mask");

  const Cloud msg;
  std::vector<LmscPointField> fields;
  const LmscPointCloud2 c = lmsc::borrow_cloud(msg, fields);
  expect(c.fields == fields.data() && c.num_fields == 2 && std::string(c.fields[1].name) == "ring" &&
             c.fields[1].offset == 20 && c.fields[1].datatype == LMSC_UINT16 && c.fields[1].count == 1,
         "borrow_cloud: the field table");
  expect(c.point_step == 32 && c.row_step == 96 && c.width == 3 && c.height == 2 && c.is_bigendian == 1 &&
             c.is_dense == 0,
         "borrow_cloud: the layout");
  expect(c.data == msg.data.data() && c.data_len == 192, "borrow_cloud: the data borrowed, not copied");

  if (failures) return 1;
  std::printf("node helpers: ok\n");
  return 0;
}
