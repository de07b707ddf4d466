// Tag families of libapriltag, optionally re-laid-out with a wider black border.
//
// libapriltag reads a family's geometry from its struct: the quad it finds is the
// outer edge of the black border, `width_at_border` is the number of bit cells
// across that edge, and `bit_x/bit_y` locate the data bits in those cells.  A tag
// printed with a b-bit black border (Kalibr's AprilGrid: blackTagBorder = 2) is
// the stock code with every data bit shifted by (b - 1) cells and the width grown
// by 2 (b - 1); the stock decoder then reads it unchanged.
#pragma once

#include <memory>
#include <string>
#include <vector>

extern "C" {
#include "apriltag.h"
}

namespace rigcal {

// Owns a family struct (codes and bit layout copied from the stock family).
class TagFamily {
 public:
  // Throws std::invalid_argument for an unknown name or an unsupported border.
  TagFamily(const std::string& name, int black_border_bits);
  ~TagFamily();
  TagFamily(const TagFamily&) = delete;
  TagFamily& operator=(const TagFamily&) = delete;

  apriltag_family_t* get() { return &family_; }
  const std::string& name() const { return name_; }
  int black_border_bits() const { return black_border_bits_; }

  // Names of the stock families libapriltag 3.3 ships.
  static std::vector<std::string> StockNames();

 private:
  std::string name_;
  int black_border_bits_;
  apriltag_family_t family_{};
  std::vector<uint64_t> codes_;
  std::vector<uint32_t> bit_x_, bit_y_;
  std::string family_name_;
};

}  // namespace rigcal
