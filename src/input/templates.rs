//! Prompt templates: how a goal text becomes the prompts that are embedded.
//!
//! CLIP was trained on captions, so "a photo of a {}." often scores better than a bare noun, and
//! averaging over the 80 ImageNet templates (prompt ensembling) is better still. The templates ship
//! inside the binary so a server never depends on a data file at run time.

use crate::error::ServiceError;

/// The 80 prompt templates CLIP used for ImageNet zero-shot classification, one `{}` each.
pub(crate) const IMAGENET80: &str = include_str!("../../data/imagenet80_templates.txt");

/// The single template of CLIP's paper for most data sets.
pub(crate) const PHOTO: &str = "a photo of a {}.";

/// A choice of templates for one request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Templates {
    /// The text is used verbatim.
    None,
    /// `"a photo of a {}."`.
    Photo,
    /// The 80 ImageNet templates.
    ImageNet80,
    /// A caller's own list; each contains `{}`.
    Custom(Vec<String>),
}

impl Templates {
    /// Checks a custom list: it must be non-empty and every template must contain `{}`.
    pub(crate) fn custom(list: Vec<String>) -> Result<Self, ServiceError> {
        if list.is_empty() {
            return Err(ServiceError::invalid(
                "custom_templates is empty but templates is TEMPLATE_SET_CUSTOM",
            ));
        }
        if let Some((i, _)) = list.iter().enumerate().find(|(_, t)| !t.contains("{}")) {
            return Err(ServiceError::invalid(format!(
                "custom_templates[{i}] has no \"{{}}\" placeholder"
            )));
        }
        Ok(Self::Custom(list))
    }

    /// The prompts to embed for `text`, in template order.
    pub(crate) fn prompts(&self, text: &str) -> Vec<String> {
        match self {
            Self::None => vec![text.to_string()],
            Self::Photo => vec![fill(PHOTO, text)],
            Self::ImageNet80 => imagenet80().map(|t| fill(t, text)).collect(),
            Self::Custom(list) => list.iter().map(|t| fill(t, text)).collect(),
        }
    }
}

/// The ImageNet templates, one per line.
pub fn imagenet80() -> impl Iterator<Item = &'static str> {
    IMAGENET80.lines().map(str::trim).filter(|l| !l.is_empty())
}

fn fill(template: &str, text: &str) -> String {
    template.replacen("{}", text, 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn imagenet_has_80_templates_with_placeholders() {
        let all: Vec<_> = imagenet80().collect();
        assert_eq!(all.len(), 80);
        assert!(all.iter().all(|t| t.contains("{}")));
        assert_eq!(all[0], "a bad photo of a {}.");
    }

    #[test]
    fn prompts_fill_the_placeholder() {
        assert_eq!(Templates::None.prompts("a red W"), vec!["a red W"]);
        assert_eq!(Templates::Photo.prompts("dog"), vec!["a photo of a dog."]);
        let p = Templates::ImageNet80.prompts("snake");
        assert_eq!(p.len(), 80);
        assert_eq!(p[0], "a bad photo of a snake.");
        let c = Templates::custom(vec!["{} on a table".into(), "x {}".into()]).unwrap();
        assert_eq!(c.prompts("cup"), vec!["cup on a table", "x cup"]);
    }

    #[test]
    fn custom_templates_are_checked() {
        assert!(Templates::custom(vec![]).is_err());
        let err = Templates::custom(vec!["{} ok".into(), "no slot".into()]).unwrap_err();
        assert!(err.to_string().contains("custom_templates[1]"), "{err}");
    }
}
