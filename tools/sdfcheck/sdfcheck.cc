// sdfcheck: "would Gazebo accept this SDF file?", answered by libsdformat12, the SDFormat parser
// that Gazebo Fortress itself uses.
//
//   sdfcheck [--allow-warnings] [--expect-static] [--quiet] [--json OUT] FILE...
//
// For each FILE, in this order (any failure makes the exit status 1; a usage error is 2):
//   1. the file exists (sdf::filesystem::exists);
//   2. sdf::Root::Load: every sdf::Error is printed as "error[CODE NAME] file:line: message";
//      warnings that the parser prints through its console (unknown elements, deprecated
//      values, ...) are captured and printed as "warning: ..." and fail the check unless
//      --allow-warnings;
//   3. the checks that `ign sdf -k` (libsdformat12's cmdCheck) runs after the load:
//      checkCanonicalLinkNames, checkJointParentChildLinkNames, checkFrameAttachedToGraph,
//      checkPoseRelativeToGraph, recursiveSiblingUniqueNames; plus recursiveSameTypeUniqueNames,
//      recursiveSiblingNoDoubleColonInNames, checkJointParentChildNames and, per world and model,
//      ValidateGraphs();
//   4. a walk over every world / model (nested too) / link / collision / visual:
//      the link inertia is physically valid (ignition::math::MassMatrix3::IsValid: mass > 0,
//      positive-definite moment matrix, principal moments satisfy the triangle inequality),
//      every collision and visual has a geometry with positive sizes (box, cylinder, sphere,
//      capsule, ellipsoid, plane), every mesh/heightmap URI that names a local file exists,
//      every pose resolves (SemanticPose().Resolve());
//      pybullet rule (not an SDFormat rule): every <inertial> element has an <inertia> child
//      (pybullet.loadSDF rejects the whole file otherwise); with --expect-static, every top-level
//      model is <static> as the parser reads it;
//   5. libsdformat12's own cmdCheck(FILE), the function `ign sdf -k FILE` calls, must return 0.
// --json OUT writes what the parser read (worlds: gravity, wind; models: static, pose, links,
// collision/visual geometry), so that a test can compare it with what the generator meant.
//
// Not checked: anything that needs a Gazebo server (plugins, physics, rendering, sensors,
// Fuel/model:// URIs that are not local files).

#include <cmath>
#include <cstring>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

#include <ignition/math/Inertial.hh>
#include <ignition/math/MassMatrix3.hh>
#include <ignition/math/Pose3.hh>

#include <sdf/Box.hh>
#include <sdf/Capsule.hh>
#include <sdf/Collision.hh>
#include <sdf/Console.hh>
#include <sdf/Cylinder.hh>
#include <sdf/Element.hh>
#include <sdf/Ellipsoid.hh>
#include <sdf/Error.hh>
#include <sdf/Filesystem.hh>
#include <sdf/Geometry.hh>
#include <sdf/Heightmap.hh>
#include <sdf/Link.hh>
#include <sdf/Mesh.hh>
#include <sdf/Model.hh>
#include <sdf/ParserConfig.hh>
#include <sdf/Plane.hh>
#include <sdf/Root.hh>
#include <sdf/SemanticPose.hh>
#include <sdf/Sphere.hh>
#include <sdf/Visual.hh>
#include <sdf/World.hh>
#include <sdf/parser.hh>

// Exported by libsdformat12: the body of `ign sdf -k` (prints "Valid." and returns 0, or -1).
extern "C" int cmdCheck(const char *_path);

namespace
{
const char *CodeName(sdf::ErrorCode _c)
{
  using E = sdf::ErrorCode;
  switch (_c)
  {
    case E::NONE: return "NONE";
    case E::FILE_READ: return "FILE_READ";
    case E::DUPLICATE_NAME: return "DUPLICATE_NAME";
    case E::RESERVED_NAME: return "RESERVED_NAME";
    case E::ATTRIBUTE_MISSING: return "ATTRIBUTE_MISSING";
    case E::ATTRIBUTE_INVALID: return "ATTRIBUTE_INVALID";
    case E::ATTRIBUTE_DEPRECATED: return "ATTRIBUTE_DEPRECATED";
    case E::ATTRIBUTE_INCORRECT_TYPE: return "ATTRIBUTE_INCORRECT_TYPE";
    case E::ELEMENT_MISSING: return "ELEMENT_MISSING";
    case E::ELEMENT_INVALID: return "ELEMENT_INVALID";
    case E::ELEMENT_DEPRECATED: return "ELEMENT_DEPRECATED";
    case E::ELEMENT_INCORRECT_TYPE: return "ELEMENT_INCORRECT_TYPE";
    case E::URI_INVALID: return "URI_INVALID";
    case E::URI_LOOKUP: return "URI_LOOKUP";
    case E::DIRECTORY_NONEXISTANT: return "DIRECTORY_NONEXISTANT";
    case E::MODEL_CANONICAL_LINK_INVALID: return "MODEL_CANONICAL_LINK_INVALID";
    case E::MODEL_WITHOUT_LINK: return "MODEL_WITHOUT_LINK";
    case E::NESTED_MODELS_UNSUPPORTED: return "NESTED_MODELS_UNSUPPORTED";
    case E::LINK_INERTIA_INVALID: return "LINK_INERTIA_INVALID";
    case E::JOINT_CHILD_LINK_INVALID: return "JOINT_CHILD_LINK_INVALID";
    case E::JOINT_PARENT_LINK_INVALID: return "JOINT_PARENT_LINK_INVALID";
    case E::JOINT_PARENT_SAME_AS_CHILD: return "JOINT_PARENT_SAME_AS_CHILD";
    case E::FRAME_ATTACHED_TO_INVALID: return "FRAME_ATTACHED_TO_INVALID";
    case E::FRAME_ATTACHED_TO_CYCLE: return "FRAME_ATTACHED_TO_CYCLE";
    case E::FRAME_ATTACHED_TO_GRAPH_ERROR: return "FRAME_ATTACHED_TO_GRAPH_ERROR";
    case E::POSE_RELATIVE_TO_INVALID: return "POSE_RELATIVE_TO_INVALID";
    case E::POSE_RELATIVE_TO_CYCLE: return "POSE_RELATIVE_TO_CYCLE";
    case E::POSE_RELATIVE_TO_GRAPH_ERROR: return "POSE_RELATIVE_TO_GRAPH_ERROR";
    case E::STRING_READ: return "STRING_READ";
    case E::MODEL_PLACEMENT_FRAME_INVALID: return "MODEL_PLACEMENT_FRAME_INVALID";
    case E::VERSION_DEPRECATED: return "VERSION_DEPRECATED";
    case E::MERGE_INCLUDE_UNSUPPORTED: return "MERGE_INCLUDE_UNSUPPORTED";
    default: return "OTHER";
  }
}

struct Report
{
  std::string file;
  int errors = 0;
  int warnings = 0;
  bool quiet = false;

  void Error(const std::string &_what)
  {
    ++this->errors;
    std::cout << this->file << ": error: " << _what << "\n";
  }

  void SdfErrors(const sdf::Errors &_errs, const std::string &_stage)
  {
    for (const auto &e : _errs)
    {
      std::ostringstream s;
      s << "[" << _stage << "] [" << static_cast<int>(e.Code()) << " "
        << CodeName(e.Code()) << "]";
      if (e.FilePath())
        s << " " << *e.FilePath();
      if (e.LineNumber())
        s << ":" << *e.LineNumber();
      if (e.XmlPath())
        s << " " << *e.XmlPath();
      s << ": " << e.Message();
      this->Error(s.str());
    }
  }

  // Lines the parser printed: "Error ..." counts as an error, "Warning ..." as a warning, the
  // rest is shown as information.
  void Console(const std::vector<std::string> &_lines, const std::string &_stage)
  {
    for (const auto &line : _lines)
    {
      if (line.rfind("Error", 0) == 0)
        this->Error("[" + _stage + "] parser: " + line);
      else if (line.rfind("Warning", 0) == 0)
      {
        ++this->warnings;
        std::cout << this->file << ": warning: [" << _stage << "] parser: " << line << "\n";
      }
      else if (!this->quiet)
        std::cout << this->file << ": [" << _stage << "] parser: " << line << "\n";
    }
  }

  void Info(const std::string &_what) const
  {
    if (!this->quiet)
      std::cout << this->file << ": " << _what << "\n";
  }
};

// Console output of the parser (sdfwarn/sdferr/sdfmsg), captured so that warnings count.
std::vector<std::string> CleanLines(const std::string &_text);

std::vector<std::string> TakeConsole(std::ostringstream &_buf)
{
  auto lines = CleanLines(_buf.str());
  _buf.str("");
  _buf.clear();
  return lines;
}

std::vector<std::string> CleanLines(const std::string &_text)
{
  std::vector<std::string> lines;
  std::istringstream in(_text);
  std::string line;
  while (std::getline(in, line))
  {
    // strip ANSI colour codes
    std::string clean;
    for (size_t i = 0; i < line.size(); ++i)
    {
      if (line[i] == '\033')
      {
        while (i < line.size() && line[i] != 'm')
          ++i;
        continue;
      }
      clean += line[i];
    }
    if (clean.find_first_not_of(" \t\r") != std::string::npos)
      lines.push_back(clean);
  }
  return lines;
}

// Redirects std::cerr (and std::cout with _out) into a buffer for its lifetime.
class Capture
{
  public: explicit Capture(bool _out = false) : out(_out)
  {
    std::cout.flush();
    this->oldErr = std::cerr.rdbuf(this->buf.rdbuf());
    if (this->out)
      this->oldOut = std::cout.rdbuf(this->buf.rdbuf());
  }

  public: ~Capture() { this->Restore(); }

  // Restores the streams; the lines that begin with Error, Warning or Valid (the XML subtrees
  // that some checks dump are left out).
  public: std::vector<std::string> Lines()
  {
    this->Restore();
    std::vector<std::string> keep;
    for (const auto &l : CleanLines(this->buf.str()))
      if (l.rfind("Error", 0) == 0 || l.rfind("Warning", 0) == 0 || l.rfind("Valid", 0) == 0)
        keep.push_back(l);
    this->buf.str("");
    return keep;
  }

  private: void Restore()
  {
    if (this->oldErr)
      std::cerr.rdbuf(this->oldErr);
    if (this->oldOut)
      std::cout.rdbuf(this->oldOut);
    this->oldErr = nullptr;
    this->oldOut = nullptr;
  }

  private: bool out;
  private: std::ostringstream buf;
  private: std::streambuf *oldErr = nullptr;
  private: std::streambuf *oldOut = nullptr;
};

bool Positive(double _v) { return std::isfinite(_v) && _v > 0; }

std::string Vec(const ignition::math::Vector3d &_v)
{
  std::ostringstream s;
  s << _v.X() << " " << _v.Y() << " " << _v.Z();
  return s.str();
}

void CheckGeometry(Report &_r, const sdf::Geometry *_g, const std::string &_where,
                   const std::string &_dir)
{
  using T = sdf::GeometryType;
  if (!_g || _g->Type() == T::EMPTY)
  {
    _r.Error(_where + ": no geometry (or <empty/>)");
    return;
  }
  switch (_g->Type())
  {
    case T::BOX:
    {
      auto s = _g->BoxShape()->Size();
      if (!Positive(s.X()) || !Positive(s.Y()) || !Positive(s.Z()))
        _r.Error(_where + ": box size must be positive, got " + Vec(s));
      break;
    }
    case T::CYLINDER:
      if (!Positive(_g->CylinderShape()->Radius()) || !Positive(_g->CylinderShape()->Length()))
        _r.Error(_where + ": cylinder radius and length must be positive");
      break;
    case T::SPHERE:
      if (!Positive(_g->SphereShape()->Radius()))
        _r.Error(_where + ": sphere radius must be positive");
      break;
    case T::CAPSULE:
      if (!Positive(_g->CapsuleShape()->Radius()) || !Positive(_g->CapsuleShape()->Length()))
        _r.Error(_where + ": capsule radius and length must be positive");
      break;
    case T::ELLIPSOID:
    {
      auto s = _g->EllipsoidShape()->Radii();
      if (!Positive(s.X()) || !Positive(s.Y()) || !Positive(s.Z()))
        _r.Error(_where + ": ellipsoid radii must be positive, got " + Vec(s));
      break;
    }
    case T::PLANE:
    {
      const auto *p = _g->PlaneShape();
      if (p->Normal().Length() <= 0 || !Positive(p->Size().X()) || !Positive(p->Size().Y()))
        _r.Error(_where + ": plane needs a non-zero normal and a positive size");
      break;
    }
    case T::MESH:
    case T::HEIGHTMAP:
    {
      std::string uri = _g->Type() == T::MESH ? _g->MeshShape()->Uri()
                                               : _g->HeightmapShape()->Uri();
      std::string path;
      if (uri.rfind("file://", 0) == 0)
        path = uri.substr(7);
      else if (uri.find("://") == std::string::npos)
        path = (!uri.empty() && uri[0] == '/') ? uri : sdf::filesystem::append(_dir, uri);
      if (uri.empty())
        _r.Error(_where + ": mesh/heightmap without a URI");
      else if (!path.empty() && !sdf::filesystem::exists(path))
        _r.Error(_where + ": file not found: " + uri + " (looked at " + path + ")");
      else if (path.empty())
        _r.Info(_where + ": URI " + uri + " not checked (not a local file)");
      break;
    }
    default:
      break;
  }
}

void CheckPose(Report &_r, const sdf::SemanticPose &_p, const std::string &_where)
{
  ignition::math::Pose3d pose;
  sdf::Errors errs = _p.Resolve(pose);
  if (!errs.empty())
    _r.SdfErrors(errs, "pose " + _where);
  else if (!pose.Pos().IsFinite() || !pose.Rot().IsFinite())
    _r.Error(_where + ": pose is not finite");
}

void CheckLink(Report &_r, const sdf::Link *_l, const std::string &_where,
               const std::string &_dir)
{
  const auto &inertial = _l->Inertial();
  const auto &mm = inertial.MassMatrix();
  if (!mm.IsValid())
  {
    std::ostringstream s;
    s << _where << ": invalid inertia (mass " << mm.Mass() << ", diagonal "
      << Vec(mm.DiagonalMoments()) << ", off-diagonal " << Vec(mm.OffDiagonalMoments())
      << ", principal moments " << Vec(mm.PrincipalMoments())
      << "): need mass > 0, a positive-definite moment matrix and principal moments that "
         "satisfy the triangle inequality";
    _r.Error(s.str());
  }
  // pybullet.loadSDF rejects a file with an <inertial> that has no <inertia>; SDFormat itself
  // fills in the default (1, 1, 1). Checked on the element, before defaults apply.
  sdf::ElementPtr el = _l->Element();
  if (el && el->HasElement("inertial"))
  {
    sdf::ElementPtr in = el->GetElement("inertial");
    bool hasInertia = false;
    for (auto c = in->GetFirstElement(); c; c = c->GetNextElement())
      if (c->GetName() == "inertia")
        hasInertia = true;
    if (!hasInertia)
      _r.Error(_where + ": <inertial> without <inertia> (valid SDFormat, but pybullet.loadSDF "
                        "rejects the whole file)");
  }
  CheckPose(_r, _l->SemanticPose(), _where);
  for (uint64_t i = 0; i < _l->CollisionCount(); ++i)
  {
    const auto *c = _l->CollisionByIndex(i);
    std::string w = _where + "/collision[" + c->Name() + "]";
    CheckGeometry(_r, c->Geom(), w, _dir);
    CheckPose(_r, c->SemanticPose(), w);
  }
  for (uint64_t i = 0; i < _l->VisualCount(); ++i)
  {
    const auto *v = _l->VisualByIndex(i);
    std::string w = _where + "/visual[" + v->Name() + "]";
    CheckGeometry(_r, v->Geom(), w, _dir);
    CheckPose(_r, v->SemanticPose(), w);
  }
}

struct Counts
{
  int models = 0, staticModels = 0, links = 0, collisions = 0, visuals = 0;
};

void CheckModel(Report &_r, const sdf::Model *_m, const std::string &_where,
                const std::string &_dir, Counts &_n)
{
  ++_n.models;
  if (_m->Static())
    ++_n.staticModels;
  _r.SdfErrors(_m->ValidateGraphs(), "graphs " + _where);
  CheckPose(_r, _m->SemanticPose(), _where);
  if (_m->LinkCount() == 0 && _m->ModelCount() == 0)
    _r.Error(_where + ": model without a link");
  for (uint64_t i = 0; i < _m->LinkCount(); ++i)
  {
    const auto *l = _m->LinkByIndex(i);
    ++_n.links;
    _n.collisions += static_cast<int>(l->CollisionCount());
    _n.visuals += static_cast<int>(l->VisualCount());
    CheckLink(_r, l, _where + "/link[" + l->Name() + "]", _dir);
  }
  for (uint64_t i = 0; i < _m->ModelCount(); ++i)
  {
    const auto *m = _m->ModelByIndex(i);
    CheckModel(_r, m, _where + "/model[" + m->Name() + "]", _dir, _n);
  }
}

// -- --json: what the parser read, so that a caller can compare it with what it meant ---------
std::string J(const std::string &_s)
{
  std::string o = "\"";
  for (char c : _s)
  {
    if (c == '"' || c == '\\')
      o += '\\', o += c;
    else if (static_cast<unsigned char>(c) < 0x20)
    {
      char b[8];
      std::snprintf(b, sizeof(b), "\\u%04x", c);
      o += b;
    }
    else
      o += c;
  }
  return o + "\"";
}

std::string J(double _v)
{
  if (!std::isfinite(_v))
    return "null";
  std::ostringstream s;
  s.precision(12);
  s << _v;
  return s.str();
}

std::string J(const ignition::math::Vector3d &_v)
{
  return "[" + J(_v.X()) + "," + J(_v.Y()) + "," + J(_v.Z()) + "]";
}

std::string J(const ignition::math::Pose3d &_p)
{
  auto e = _p.Rot().Euler();
  return "[" + J(_p.Pos().X()) + "," + J(_p.Pos().Y()) + "," + J(_p.Pos().Z()) + "," +
         J(e.X()) + "," + J(e.Y()) + "," + J(e.Z()) + "]";
}

std::string J(const sdf::Geometry *_g)
{
  using T = sdf::GeometryType;
  if (!_g)
    return "null";
  switch (_g->Type())
  {
    case T::BOX: return "{\"type\":\"box\",\"size\":" + J(_g->BoxShape()->Size()) + "}";
    case T::CYLINDER:
      return "{\"type\":\"cylinder\",\"radius\":" + J(_g->CylinderShape()->Radius()) +
             ",\"length\":" + J(_g->CylinderShape()->Length()) + "}";
    case T::SPHERE:
      return "{\"type\":\"sphere\",\"radius\":" + J(_g->SphereShape()->Radius()) + "}";
    case T::MESH: return "{\"type\":\"mesh\",\"uri\":" + J(_g->MeshShape()->Uri()) + "}";
    default: return "{\"type\":" + J(std::to_string(static_cast<int>(_g->Type()))) + "}";
  }
}

std::string JModel(const sdf::Model *_m)
{
  std::string o = "{\"name\":" + J(_m->Name()) + ",\"static\":" +
                  (_m->Static() ? "true" : "false") + ",\"pose\":" + J(_m->RawPose()) +
                  ",\"links\":[";
  for (uint64_t i = 0; i < _m->LinkCount(); ++i)
  {
    const auto *l = _m->LinkByIndex(i);
    o += std::string(i ? "," : "") + "{\"name\":" + J(l->Name()) + ",\"pose\":" +
         J(l->RawPose()) + ",\"mass\":" + J(l->Inertial().MassMatrix().Mass()) +
         ",\"collisions\":[";
    for (uint64_t c = 0; c < l->CollisionCount(); ++c)
      o += std::string(c ? "," : "") + "{\"name\":" + J(l->CollisionByIndex(c)->Name()) +
           ",\"geometry\":" + J(l->CollisionByIndex(c)->Geom()) + "}";
    o += "],\"visuals\":[";
    for (uint64_t v = 0; v < l->VisualCount(); ++v)
      o += std::string(v ? "," : "") + "{\"name\":" + J(l->VisualByIndex(v)->Name()) +
           ",\"geometry\":" + J(l->VisualByIndex(v)->Geom()) + "}";
    o += "]}";
  }
  o += "],\"models\":[";
  for (uint64_t i = 0; i < _m->ModelCount(); ++i)
    o += std::string(i ? "," : "") + JModel(_m->ModelByIndex(i));
  return o + "]}";
}

std::string JRoot(const sdf::Root &_root)
{
  std::string o = "{\"version\":" + J(_root.Element()->OriginalVersion()) + ",\"worlds\":[";
  for (uint64_t w = 0; w < _root.WorldCount(); ++w)
  {
    const auto *world = _root.WorldByIndex(w);
    o += std::string(w ? "," : "") + "{\"name\":" + J(world->Name()) + ",\"gravity\":" +
         J(world->Gravity()) + ",\"wind\":" + J(world->WindLinearVelocity()) +
         ",\"lights\":" + std::to_string(world->LightCount()) + ",\"models\":[";
    for (uint64_t i = 0; i < world->ModelCount(); ++i)
      o += std::string(i ? "," : "") + JModel(world->ModelByIndex(i));
    o += "]}";
  }
  return o + "]}";
}

int CheckFile(const std::string &_path, bool _allowWarnings, bool _expectStatic, bool _quiet,
              std::ostringstream &_console, std::string *_json)
{
  Report r;
  r.file = _path;
  r.quiet = _quiet;
  if (!sdf::filesystem::exists(_path))
  {
    r.Error("file not found");
    return 1;
  }
  std::string dir = std::filesystem::absolute(_path).parent_path().string();

  // Gazebo's defaults, except that unrecognized and deprecated elements are reported (Gazebo
  // only logs them): a misspelt element name is copied silently and then ignored.
  sdf::ParserConfig config = sdf::ParserConfig::GlobalConfig();
  config.SetUnrecognizedElementsPolicy(sdf::EnforcementPolicy::WARN);
  config.SetDeprecatedElementsPolicy(sdf::EnforcementPolicy::WARN);
  sdf::Root root;
  sdf::Errors errs = root.Load(_path, config);
  r.SdfErrors(errs, "load");
  r.Console(TakeConsole(_console), "load");
  if (!root.Element())
  {
    r.Error("the parser produced no document");
    return 1;
  }

  // What `ign sdf -k` checks after the load (libsdformat12 cmdCheck), one by one so that a
  // failure names its check. They print to std::cerr (with whole XML subtrees): captured, and
  // only their "Error"/"Warning" lines are shown.
  Capture cap;
  if (!sdf::checkCanonicalLinkNames(&root))
    r.Error("checkCanonicalLinkNames failed");
  if (!sdf::checkJointParentChildLinkNames(&root))
    r.Error("checkJointParentChildLinkNames failed");
  {
    sdf::Errors jerrs;
    sdf::checkJointParentChildNames(&root, jerrs);
    r.SdfErrors(jerrs, "checkJointParentChildNames");
  }
  if (!sdf::checkFrameAttachedToGraph(&root))
    r.Error("checkFrameAttachedToGraph failed");
  if (!sdf::checkPoseRelativeToGraph(&root))
    r.Error("checkPoseRelativeToGraph failed");
  if (!sdf::recursiveSameTypeUniqueNames(root.Element()))
    r.Error("recursiveSameTypeUniqueNames: two siblings of the same type share a name");
  if (!sdf::recursiveSiblingUniqueNames(root.Element()))
    r.Error("recursiveSiblingUniqueNames: two siblings share a name");
  if (!sdf::recursiveSiblingNoDoubleColonInNames(root.Element()))
    r.Error("recursiveSiblingNoDoubleColonInNames: a name contains '::'");
  r.Console(cap.Lines(), "checks");
  r.Console(TakeConsole(_console), "checks");

  Counts n;
  int topModels = 0, topStatic = 0;
  if (root.WorldCount() == 0 && !root.Model())
    r.Error("no <world> and no <model>");
  for (uint64_t w = 0; w < root.WorldCount(); ++w)
  {
    const auto *world = root.WorldByIndex(w);
    std::string where = "world[" + world->Name() + "]";
    r.SdfErrors(world->ValidateGraphs(), "graphs " + where);
    for (uint64_t i = 0; i < world->ModelCount(); ++i)
    {
      const auto *m = world->ModelByIndex(i);
      ++topModels;
      if (m->Static())
        ++topStatic;
      else if (_expectStatic)
        r.Error(where + "/model[" + m->Name() + "]: not static (--expect-static)");
      CheckModel(r, m, where + "/model[" + m->Name() + "]", dir, n);
    }
  }
  if (const auto *m = root.Model())
  {
    ++topModels;
    if (m->Static())
      ++topStatic;
    else if (_expectStatic)
      r.Error("model[" + m->Name() + "]: not static (--expect-static)");
    CheckModel(r, m, "model[" + m->Name() + "]", dir, n);
  }
  r.Console(TakeConsole(_console), "walk");

  // The library's own `ign sdf -k` routine, unchanged (it loads the file again, with Gazebo's
  // default parser config). It prints "Valid." or its errors; its verdict is its return value.
  int k;
  {
    Capture kcap(true);
    k = cmdCheck(_path.c_str());
    auto lines = kcap.Lines();
    auto more = TakeConsole(_console);
    lines.insert(lines.end(), more.begin(), more.end());
    for (const auto &line : lines)
      if (!_quiet || k != 0)
        std::cout << _path << ": ign sdf -k: " << line << "\n";
  }
  if (k != 0)
    r.Error("libsdformat12 cmdCheck (ign sdf -k) returned " + std::to_string(k));

  std::ostringstream s;
  s << "SDF " << root.Element()->OriginalVersion() << " (read as " << root.Version() << "), " << root.WorldCount() << " world(s), " << topModels
    << " top-level model(s) (" << topStatic << " static), " << n.links << " link(s), "
    << n.collisions << " collision(s), " << n.visuals << " visual(s); " << r.errors
    << " error(s), " << r.warnings << " warning(s)";
  std::cout << _path << ": " << s.str() << "\n";

  bool ok = r.errors == 0 && (_allowWarnings || r.warnings == 0);
  if (_json)
    *_json = "{\"path\":" + J(_path) + ",\"ok\":" + (ok ? "true" : "false") +
             ",\"errors\":" + std::to_string(r.errors) + ",\"warnings\":" +
             std::to_string(r.warnings) + ",\"sdf\":" + JRoot(root) + "}";
  std::cout << _path << ": " << (ok ? "OK" : "FAILED") << "\n";
  return ok ? 0 : 1;
}
}  // namespace

int main(int argc, char **argv)
{
  bool allowWarnings = false, expectStatic = false, quiet = false;
  std::string jsonPath;
  std::vector<std::string> files;
  for (int i = 1; i < argc; ++i)
  {
    std::string a = argv[i];
    if (a == "--allow-warnings")
      allowWarnings = true;
    else if (a == "--expect-static")
      expectStatic = true;
    else if (a == "--quiet" || a == "-q")
      quiet = true;
    else if (a == "--json" && i + 1 < argc)
      jsonPath = argv[++i];
    else if (a == "--help" || a == "-h")
    {
      std::cout << "usage: sdfcheck [--allow-warnings] [--expect-static] [--quiet] [--json OUT] FILE...\n"
                   "Checks each SDF file with libsdformat12 (the parser Gazebo Fortress uses):\n"
                   "Root::Load errors and warnings, the `ign sdf -k` checks, inertia validity,\n"
                   "geometry sizes, local file URIs. Exit 0 only if every file passes.\n"
                   "--json OUT: also write what the parser read (models, poses, geometry).\n";
      return 0;
    }
    else if (!a.empty() && a[0] == '-')
    {
      std::cerr << "sdfcheck: unknown option " << a << "\n";
      return 2;
    }
    else
      files.push_back(a);
  }
  if (files.empty())
  {
    std::cerr << "usage: sdfcheck [--allow-warnings] [--expect-static] [--quiet] [--json OUT] FILE...\n";
    return 2;
  }

  // Route the parser's console (warnings, errors it prints rather than returns) into a buffer.
  std::ostringstream console;
  sdf::Console::Instance()->SetQuiet(false);
  sdf::Console::Instance()->GetMsgStream().SetStream(&console);

  int failed = 0;
  std::string json = "[";
  for (const auto &f : files)
  {
    std::string one;
    failed += CheckFile(f, allowWarnings, expectStatic, quiet, console, &one);
    if (one.empty())  // not parsed at all
      one = "{\"path\":" + J(f) + ",\"ok\":false,\"sdf\":null}";
    json += (json.size() > 1 ? ",\n" : "") + one;
  }
  if (!jsonPath.empty())
  {
    std::ofstream out(jsonPath);
    out << json << "]\n";
    if (!out)
    {
      std::cerr << "sdfcheck: cannot write " << jsonPath << "\n";
      return 2;
    }
  }
  return failed ? 1 : 0;
}
