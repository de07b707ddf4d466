#include "families.h"

#include <functional>
#include <map>
#include <stdexcept>

extern "C" {
#include "tag16h5.h"
#include "tag25h9.h"
#include "tag36h10.h"
#include "tag36h11.h"
#include "tagCircle21h7.h"
#include "tagCircle49h12.h"
#include "tagCustom48h12.h"
#include "tagStandard41h12.h"
#include "tagStandard52h13.h"
}

namespace rigcal {
namespace {

struct StockFamily {
  std::function<apriltag_family_t*()> create;
  std::function<void(apriltag_family_t*)> destroy;
};

const std::map<std::string, StockFamily>& StockFamilies() {
  static const std::map<std::string, StockFamily> table = {
      {"tag16h5", {tag16h5_create, tag16h5_destroy}},
      {"tag25h9", {tag25h9_create, tag25h9_destroy}},
      {"tag36h10", {tag36h10_create, tag36h10_destroy}},
      {"tag36h11", {tag36h11_create, tag36h11_destroy}},
      {"tagCircle21h7", {tagCircle21h7_create, tagCircle21h7_destroy}},
      {"tagCircle49h12", {tagCircle49h12_create, tagCircle49h12_destroy}},
      {"tagCustom48h12", {tagCustom48h12_create, tagCustom48h12_destroy}},
      {"tagStandard41h12", {tagStandard41h12_create, tagStandard41h12_destroy}},
      {"tagStandard52h13", {tagStandard52h13_create, tagStandard52h13_destroy}},
  };
  return table;
}

}  // namespace

std::vector<std::string> TagFamily::StockNames() {
  std::vector<std::string> names;
  for (const auto& entry : StockFamilies()) names.push_back(entry.first);
  return names;
}

TagFamily::TagFamily(const std::string& name, int black_border_bits)
    : name_(name), black_border_bits_(black_border_bits) {
  const auto found = StockFamilies().find(name);
  if (found == StockFamilies().end())
    throw std::invalid_argument("unknown tag family '" + name + "'");
  if (black_border_bits < 1 || black_border_bits > 4)
    throw std::invalid_argument("black_border_bits must be 1..4, got " +
                                std::to_string(black_border_bits));
  apriltag_family_t* stock = found->second.create();
  const bool reversed = stock->reversed_border;
  if (reversed && black_border_bits != 1) {
    found->second.destroy(stock);
    throw std::invalid_argument("family '" + name +
                                "' has a reversed (inner) border; only black_border_bits=1 is "
                                "supported for it");
  }
  const uint32_t shift = static_cast<uint32_t>(black_border_bits - 1);
  codes_.assign(stock->codes, stock->codes + stock->ncodes);
  for (uint32_t i = 0; i < stock->nbits; ++i) {
    bit_x_.push_back(stock->bit_x[i] + shift);
    bit_y_.push_back(stock->bit_y[i] + shift);
  }
  family_name_ = name;
  family_.ncodes = stock->ncodes;
  family_.codes = codes_.data();
  family_.width_at_border = stock->width_at_border + 2 * static_cast<int>(shift);
  family_.total_width = stock->total_width + 2 * static_cast<int>(shift);
  family_.reversed_border = reversed;
  family_.nbits = stock->nbits;
  family_.bit_x = bit_x_.data();
  family_.bit_y = bit_y_.data();
  family_.h = stock->h;
  family_.name = family_name_.data();
  family_.impl = nullptr;
  found->second.destroy(stock);
}

TagFamily::~TagFamily() = default;  // the detector frees `impl` when it drops the family

}  // namespace rigcal
